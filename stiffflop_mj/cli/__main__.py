"""`python -m stiffflop_mj.cli` runs the `stiffflop` command."""

from stiffflop_mj.cli.main import main

raise SystemExit(main())
