"""``python -m benchmarks``: the quick job (see :mod:`benchmarks.quick`)."""

from benchmarks.quick import main

raise SystemExit(main())
