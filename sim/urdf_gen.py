"""Write sim/pa10.urdf from the PA-10 model (drivers/pa10/model.py), the one source of truth.

Run `python -m vfd_sim.urdf_gen` after changing the model; tests/test_kinematics.py fails while the
committed file differs from the generated text.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vfd_drivers.pa10.model import urdf

URDF_PATH = Path(__file__).with_name("pa10.urdf")


def main(argv: list[str] | None = None) -> int:
    """Write the URDF (to the path given as the first argument, default sim/pa10.urdf)."""
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else URDF_PATH
    path.write_text(urdf(), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
