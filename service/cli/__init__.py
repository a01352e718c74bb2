"""The `bodies` command line: `service.cli.main:main`."""
