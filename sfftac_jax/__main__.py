"""`python -m sfftac_jax COMMAND ...`: see `python -m sfftac_jax --help`."""

import sys

from sfftac_jax.devices import prefer_mjx_compiles, use_all_cpu_cores

use_all_cpu_cores()
prefer_mjx_compiles(sys.argv[1:])

from sfftac_jax.cli import main  # noqa: E402

raise SystemExit(main())
