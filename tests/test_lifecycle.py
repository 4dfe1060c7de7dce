"""The device lifecycle, pinned as a table: (state, operation, hook outcome) → state, error.

A dummy actuator records which hooks ran; every operation is tried in every state with the
hook succeeding, raising a DeviceFault and raising a foreign exception (OSError), after
ros2_control's hardware-component lifecycle (a failed configure returns to UNCONFIGURED).
"""

from __future__ import annotations

import gc
import logging

import pytest

from vfd_hal.device import Actuator, State
from vfd_hal.errors import DeviceFault, DeviceTimeout, LifecycleError, ParamsError

U, I, A, F, X = (State.UNCONFIGURED, State.INACTIVE, State.ACTIVE, State.FAULT,
                 State.FINALIZED)


class Dummy(Actuator):
    """An actuator whose hooks fail on request: `fail[hook] = exception`."""

    kind = "arm"
    backend_name = "dummy"

    def __init__(self) -> None:
        super().__init__()
        self.fail: dict[str, BaseException] = {}
        self.calls: list[str] = []

    def _hook(self, name: str):
        self.calls.append(name)
        exc = self.fail.pop(name, None)
        if exc is not None:
            raise exc
        return name

    def _on_configure(self): self._hook("configure")
    def _on_activate(self): self._hook("activate")
    def _on_deactivate(self): self._hook("deactivate")
    def _on_close(self): self._hook("close")
    def _on_recover(self): self._hook("recover")
    def _safe_stop(self): self.calls.append("safe_stop")
    def _read(self): return self._hook("read")
    def _write(self, command): self._hook("write")


def in_state(state: State) -> Dummy:
    d = Dummy()
    if state in (I, A, F):
        d.configure()
    if state is A:
        d.activate()
    if state is F:
        d.fault("test")
    if state is X:
        d.close()
    d.calls.clear()
    return d


OPS = {
    "configure": lambda d: d.configure(),
    "activate": lambda d: d.activate(),
    "deactivate": lambda d: d.deactivate(),
    "read": lambda d: d.read(),
    "write": lambda d: d.write(None),
    "recover": lambda d: d.recover(),
    "close": lambda d: d.close(),
}

# (state, op) → (state after success, state after the hook raised, hook that runs);
# None as the first element: LifecycleError in that state, whatever the hook would do.
TABLE = {
    (U, "configure"): (I, U, "configure"),
    (U, "activate"): None, (U, "read"): None, (U, "write"): None, (U, "recover"): None,
    (U, "deactivate"): (U, U, None), (U, "close"): (X, X, None),
    (I, "configure"): None, (I, "write"): None, (I, "recover"): None,
    (I, "activate"): (A, F, "activate"), (I, "read"): (I, F, "read"),
    (I, "deactivate"): (I, I, None), (I, "close"): (X, X, "close"),
    (A, "configure"): None, (A, "activate"): None, (A, "recover"): None,
    (A, "read"): (A, F, "read"), (A, "write"): (A, F, "write"),
    (A, "deactivate"): (I, F, "deactivate"), (A, "close"): (X, X, "close"),
    (F, "configure"): None, (F, "activate"): None, (F, "read"): None, (F, "write"): None,
    (F, "recover"): (I, F, "recover"), (F, "deactivate"): (F, F, None),
    (F, "close"): (X, X, "close"),
    **{(X, op): None for op in OPS if op not in ("close", "deactivate")},
    (X, "close"): (X, X, None), (X, "deactivate"): (X, X, None),
}


def test_the_table_covers_every_state_and_operation():
    assert set(TABLE) == {(s, op) for s in (U, I, A, F, X) for op in OPS}


@pytest.mark.parametrize("outcome", ["ok", "device_fault", "os_error"])
@pytest.mark.parametrize("state,op", list(TABLE), ids=lambda v: getattr(v, "value", v))
def test_lifecycle_table(state, op, outcome):
    d = in_state(state)
    entry = TABLE[(state, op)]
    if entry is None:
        with pytest.raises(LifecycleError, match=f"{op}\\(\\)|needs"):
            OPS[op](d)
        assert d.state is state
        assert not [c for c in d.calls if c != "safe_stop"]  # no hook ran
        return
    ok_state, failed_state, hook = entry
    if outcome != "ok" and hook is not None:
        d.fail[hook] = (DeviceFault("boom", code=0x8820) if outcome == "device_fault"
                        else OSError(5, "bus gone"))
    if outcome == "ok" or hook is None or hook == "close":
        OPS[op](d)
        assert d.state is ok_state
        return
    with pytest.raises(DeviceFault) as info:
        OPS[op](d)
    assert d.state is failed_state
    assert str(info.value).startswith("arm:dummy: ")  # the prefix, added in one place
    if outcome == "os_error":  # the type is kept: callers may catch OSError too
        assert isinstance(info.value, OSError) and info.value.errno == 5
        assert "OSError: [Errno 5] bus gone" in str(info.value)
    else:
        assert info.value.code == 0x8820 and "[code 0x8820]" in str(info.value)
    if failed_state is F and state is not F:
        assert "safe_stop" in d.calls[d.calls.index(hook):]  # the safe stop ran after it


def test_a_failed_configure_is_undone_and_can_be_retried():
    d = Dummy()
    d.fail["configure"] = DeviceFault("no answer")
    with pytest.raises(DeviceFault, match="arm:dummy: no answer"):
        d.configure()
    assert d.state is U and d.calls == ["configure", "safe_stop", "close"]
    d.configure()  # the cause is gone: it works the second time
    assert d.state is I


def test_recover_of_a_never_configured_device_leaves_it_unconfigured():
    d = Dummy()
    d.fault("operator pressed the e-stop before start-up")
    d.recover()
    assert d.state is U
    with pytest.raises(LifecycleError):
        d.read()  # never an AttributeError from a half-built backend


def test_with_needs_a_device_that_reaches_active():
    d = Dummy()
    with d:
        assert d.state is A
    assert d.state is X
    with pytest.raises(LifecycleError, match="cannot be used in `with`: state is finalized"):
        with d:
            pass
    f = in_state(F)
    with pytest.raises(LifecycleError, match="state is fault"):
        with f:
            pass


def test_repr_names_the_device_and_its_state():
    d = in_state(F)
    assert repr(d) == "<Dummy arm:dummy fault (test)>"


def test_error_tree():
    assert issubclass(DeviceTimeout, DeviceFault) and issubclass(DeviceTimeout, TimeoutError)
    assert issubclass(ParamsError, ValueError)
    assert str(DeviceFault("x", code=7, device="ft:ati-netcan")) == "ft:ati-netcan: x [code 0x0007]"


def test_an_unclosed_device_is_closed_when_collected(caplog):
    d = in_state(A)
    calls = d.calls
    with caplog.at_level(logging.WARNING):
        del d
        gc.collect()
    assert "safe_stop" in calls and "close" in calls
    assert "arm:dummy was not properly shut down" in caplog.text


def test_an_actuator_left_open_is_stopped_at_exit():
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import sys
        from vfd_hal.device import Laser
        from vfd_hal.types import LaserState

        class Line(Laser):
            def _read(self): return LaserState(False)
            def _write(self, c): print("on", flush=True)
            def _safe_stop(self): print("off", flush=True)

        keep = Line()
        keep.configure(); keep.activate(); keep.write(None)
        sys.exit(0)   # no close: the exit hook must switch it off
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["on", "off"]
