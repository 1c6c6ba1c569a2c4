"""``python -m benchmarks.paper``: see :mod:`benchmarks.paper`."""

from benchmarks.paper import main

raise SystemExit(main())
