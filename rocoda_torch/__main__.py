"""`python -m rocoda_torch ...` is the `rocoda` command."""

from .cli import main

raise SystemExit(main())
