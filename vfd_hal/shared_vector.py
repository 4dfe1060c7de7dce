"""A few float64 values handed from one process to another without locks: a seqlock in
`multiprocessing.shared_memory`.

Use: feed an emulator in a process of its own (e.g. the ATI Net CAN emulator's wrench, see
vfd_drivers.ati_netcan) with the newest value of a model that lives in the driver's
process. Neither side ever blocks or waits for the other: the writer stores, the reader
takes the newest complete value.

Layout: one uint64 sequence number, then `n` float64. One writer: `write()` makes the
sequence odd, stores the values, makes it even again. A reader copies the values between
two reads of the sequence and retries while the sequence was odd or changed (a torn copy).
Sequence 0 means never written. This relies on stores becoming visible in program order,
which x86-64 guarantees (total store order); on a weakly ordered CPU a torn read is still
detected only as far as the interpreter's own memory barriers between statements order the
stores — adequate for an emulator's input, not a general-purpose primitive.

The creating process owns the block (`close()` unlinks it). On Python < 3.13 an attaching
process is unregistered from multiprocessing's resource tracker, which would otherwise
unlink the owner's block when the attaching process exits.
"""

from __future__ import annotations

import time
from multiprocessing import shared_memory

import numpy as np

# A writer holds the sequence odd for a few stores only; a reader retries for this long
# (the reader is starved only by a writer that writes again within a copy's microseconds,
# far faster than the sensor rates this serves).
_READ_BUDGET_S = 0.05


class SharedVector:
    """`n` float64 values in shared memory with one writer (see the module docstring)."""

    def __init__(self, n: int, name: str | None = None) -> None:
        """Create a new block (`name` None) or attach to the block `name` created by
        another process."""
        if n < 1:
            raise ValueError(f"a shared vector needs n >= 1 values, got {n}")
        size = 8 * (n + 1)
        self.owner = name is None
        if self.owner:
            self._shm = shared_memory.SharedMemory(create=True, size=size)
        else:
            self._shm = _attach(name)
            if self._shm.size < size:
                self._shm.close()
                raise ValueError(f"shared memory {name!r} holds {self._shm.size} bytes, "
                                 f"{n} values need {size}")
        self.n = n
        self._seq = np.ndarray((1,), dtype=np.uint64, buffer=self._shm.buf, offset=0)
        self._values = np.ndarray((n,), dtype=np.float64, buffer=self._shm.buf, offset=8)
        if self.owner:
            self._seq[0] = 0
            self._values[:] = 0.0

    @property
    def name(self) -> str:
        """What another process passes to `SharedVector(n, name)`."""
        return self._shm.name

    def write(self, values) -> None:
        """Publish `values` (n floats); one writer only."""
        v = np.asarray(values, dtype=np.float64).reshape(self.n)
        seq = int(self._seq[0])
        self._seq[0] = seq + 1  # odd: a write is under way
        self._values[:] = v
        self._seq[0] = seq + 2

    def read(self) -> tuple[int, np.ndarray]:
        """(sequence, a copy of the values) of the newest complete write; sequence 0: none yet.
        Raises RuntimeError if no complete copy could be taken within 50 ms."""
        end = None
        while True:
            for _ in range(100):
                before = int(self._seq[0])
                if before & 1:
                    continue
                values = self._values.copy()
                if int(self._seq[0]) == before:
                    return before // 2, values
            now = time.monotonic()
            if end is None:
                end = now + _READ_BUDGET_S
            elif now > end:
                raise RuntimeError(
                    f"shared vector {self.name!r}: no complete value in {_READ_BUDGET_S:g} s "
                    f"(its writer stopped mid-write, or writes faster than a copy takes)")

    def close(self) -> None:
        """Detach; the owner also removes the block. Idempotent."""
        shm, self._shm = getattr(self, "_shm", None), None
        if shm is None:
            return
        del self._seq, self._values  # numpy views must go before the buffer closes
        shm.close()
        if self.owner:
            try:
                shm.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> SharedVector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _attach(name: str) -> shared_memory.SharedMemory:
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # Python >= 3.13
    except TypeError:
        pass
    from multiprocessing import resource_tracker

    shm = shared_memory.SharedMemory(name=name)
    try:  # the owner unlinks it; this process must not (see the module docstring)
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    except Exception:  # noqa: BLE001 - a tracker that is not running has nothing to undo
        pass
    return shm
