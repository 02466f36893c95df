"""`reproduce`: every figure 2-19 of the paper and comparison.md (placeholder until built)."""


def add_parser(sub) -> None:
    p = sub.add_parser("reproduce", help="the paper's figures 2-19 and comparison.md")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(run=run)


def run(args) -> int:
    raise NotImplementedError("reproduce is not built yet")
