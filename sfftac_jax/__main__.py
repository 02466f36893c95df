"""`python -m sfftac_jax COMMAND ...`: see `python -m sfftac_jax --help`."""

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

from sfftac_jax.cli import main  # noqa: E402

raise SystemExit(main())
