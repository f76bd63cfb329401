"""``python -m cueflow_rt.bench.e2e``: the benchmark re-executes itself this way in a private
network namespace."""

from __future__ import annotations

from cueflow_rt.bench.e2e.cli import main

raise SystemExit(main())
