"""``python -m ckboo``: the ``ckboo`` command."""

from ckboo.cli import main

raise SystemExit(main())
