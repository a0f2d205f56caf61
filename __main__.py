"""``python -m drivemamba`` runs the command line."""

from drivemamba.cli import main

raise SystemExit(main())
