"""Entry point: ``python compare.py --patients all`` or ``--instances DIR``; see ``--help``."""

from ckboo.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
