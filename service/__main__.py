"""`python -m service` is the `bodies` command."""

from service.cli.main import main

raise SystemExit(main())
