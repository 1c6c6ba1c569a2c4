"""``python -m benchmarks``: the quick job (:mod:`benchmarks.quick`); ``python -m benchmarks paper``:
the paper's tables (:mod:`benchmarks.paper`); ``python -m benchmarks soak``: the 10,000-trial
reliability soak of the CADP pipeline (:mod:`benchmarks.soak`)."""

import sys

if sys.argv[1:2] == ["paper"]:
    from benchmarks.paper import main

    raise SystemExit(main(sys.argv[2:]))
if sys.argv[1:2] == ["soak"]:
    from benchmarks.soak import main

    raise SystemExit(main(sys.argv[2:]))

from benchmarks.quick import main

raise SystemExit(main())
