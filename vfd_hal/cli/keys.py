"""`vfd keys init|show`: the cell's credentials for multi-process runs (mutual TLS)."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("keys", help="create or show a cell's credentials (mutual TLS)")
    p.add_argument("action", choices=("init", "show"))
    p.add_argument("--cell", default="cell1", help="cell name (default cell1)")
    p.add_argument("--dir", default=None, metavar="DIR",
                   help="key folder (default $VFD_KEYS_DIR/<cell> or "
                        "~/.local/share/vfd/keys/<cell>)")
    p.add_argument("--host", action="append", default=[], metavar="ADDR",
                   help="another name or address the certificates are valid for (the "
                        "supervisor's address when nodes run on other hosts); repeatable")
    p.add_argument("--force", action="store_true",
                   help="re-issue everything (old certificates stop working)")
    p.set_defaults(func=run)


def run(args) -> int:
    from vfd_hal import keys

    directory = Path(args.dir).expanduser() if args.dir else keys.default_dir(args.cell)
    if args.action == "init":
        written = keys.init_keys(directory, args.cell, force=args.force,
                                 hosts=tuple(args.host))
        if written:
            for f in written:
                print(f"wrote {f} ({oct(f.stat().st_mode & 0o777)})")
        else:
            print(f"{directory}: credentials exist already (--force re-issues them)")
        return 0
    for ident in keys.IDENTITIES:
        try:
            c = keys.credential(directory, ident)
            print(f"{ident:11s} {c.cert}")
        except keys.KeysError as exc:
            print(f"{ident:11s} {exc}")
    return 0
