"""`python -m service` is the `bodies` command."""

from service.cli import main

raise SystemExit(main())
