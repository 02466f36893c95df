"""tuning.fair_table: the table built from tuner reports, and its command line (the tuner itself is tested in
test_tuning.py and test_controllers.py; here its reports are stand-ins, so the test needs no rollout)."""

import json
import math

import pytest

from tuning import fair_table


def stats(ise, p95, not_settled=0, tv=None):
    s = {"mean_ise": ise, "settle_time_p50": 1.0, "settle_time_p95": p95, "settle_time_max": 2.0 if p95 else None,
         "n_not_settled": not_settled, "n": 64, "steady_state_error": 1e-3, "peak_abs_u": [30.0, 12.0]}
    if tv is not None:
        s["torque_variation_mean"] = tv
    return s


def report(ise, certified):
    sets = {"nominal": stats(ise, 3.0), "uncertain": stats(ise + 1, None, 5)}
    dep = {cond: {"nominal": stats(ise + 2, 4.0, tv=100.0), "uncertain": stats(ise + 3, 5.0, tv=200.0)}
           for cond in ("1khz_noise_1e-3", "500hz_noise_1e-4")}
    bounds = {"bounds": {"T_max": 17.57}} if certified else {}
    return {"wall_s": 12.0, "before": {"gains": {}, **bounds, **sets}, "after": {"gains": {}, **bounds, **sets},
            "deployment": {"before": dep, "after": dep}}


def test_rows_cover_every_condition_with_defaults_and_tuned():
    rows = fair_table.rows_of("sfftac", report(7.0, True), 99.0)
    assert len(rows) == 2 * len(fair_table.CONDITIONS)
    row = next(r for r in rows if r["gains"] == "tuned" and r["condition"] == "continuous, held-out plants")
    assert row["mean_ise"] == 8.0 and math.isinf(row["settle_time_p95"]) and row["n_not_settled"] == 5
    assert row["peak_abs_u"] == 30.0 and row["t_max"] == 17.57 and row["tuning_wall_s"] == 99.0
    digital = next(r for r in rows if r["condition"] == "1 kHz + noise 1e-3, held-out plants")
    assert digital["torque_variation_mean"] == 200.0 and digital["mean_ise"] == 10.0
    # A controller without a certificate has no T_max, whatever its report holds.
    assert all(r["t_max"] is None for r in fair_table.rows_of("ct-pd", report(6.0, True), 1.0))


def test_markdown_and_csv_say_never_and_name_the_controllers():
    rows = fair_table.rows_of("ct-pid", report(6.5, False), 5.0)
    md = fair_table.table_markdown(rows)
    assert md.count("| computed-torque PID | tuned |") == len(fair_table.CONDITIONS)
    assert "never" in md and "5 / 64" in md
    lines = fair_table.table_csv(rows).splitlines()
    assert lines[0].split(",") == list(fair_table.COLUMNS) and len(lines) == 1 + len(rows)


def test_reuse_keeps_a_finished_run_with_the_same_options(tmp_path, monkeypatch):
    out = tmp_path / "ct-pd"
    out.mkdir()
    (out / "report.json").write_text(json.dumps({"wall_s": 42.0}))
    args = fair_table.build_parser().parse_args(["--out", str(tmp_path), "--reuse", "--iters", "3"])
    (out / "fair_table_argv.json").write_text(json.dumps(fair_table.tuner_argv(args, "ct-pd")))
    from tuning import optimize_gains

    monkeypatch.setattr(optimize_gains, "main", lambda argv: pytest.fail("tuned again"))
    assert fair_table.tune(args, "ct-pd", out) == 42.0
    args = fair_table.build_parser().parse_args(["--out", str(tmp_path), "--reuse", "--iters", "4"])
    calls = []
    monkeypatch.setattr(optimize_gains, "main", lambda argv: calls.append(argv) or 0)
    fair_table.tune(args, "ct-pd", out)  # other options: tuned again, into the same folder
    assert calls == [["--controller", "ct-pd", "--iters", "4", "--out", str(out)]]


def test_reuse_continues_a_run_that_has_a_checkpoint(tmp_path, monkeypatch):
    """A run of other options with a checkpoint is continued (--resume: the tuner checks its training
    options), and its wall time is the tuner's record, not this call's."""
    out = tmp_path / "ct-pd"
    out.mkdir()
    (out / "report.json").write_text(json.dumps({"wall_s": 42.0}))
    (out / "checkpoint.npz").write_bytes(b"")
    (out / "fair_table_argv.json").write_text(json.dumps(["--controller", "ct-pd", "--no-deployment"]))
    from tuning import optimize_gains

    calls = []

    def resumed(argv):
        calls.append(argv)
        (out / "report.json").write_text(json.dumps({"wall_s": 50.0}))
        return 0

    monkeypatch.setattr(optimize_gains, "main", resumed)
    args = fair_table.build_parser().parse_args(["--out", str(tmp_path), "--reuse"])
    assert fair_table.tune(args, "ct-pd", out) == 50.0
    assert calls == [["--controller", "ct-pd", "--resume", str(out)]]
    assert json.loads((out / "fair_table_argv.json").read_text()) == ["--controller", "ct-pd"]
    args = fair_table.build_parser().parse_args(["--out", str(tmp_path)])  # without --reuse: tuned afresh
    fair_table.tune(args, "ct-pd", out)
    assert calls[-1] == ["--controller", "ct-pd", "--out", str(out)]


def test_unknown_controller_is_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        fair_table.main(["--controllers", "sfftac,pid", "--out", str(tmp_path / "t")])
    assert e.value.code == 2
    assert "unknown controller(s) pid" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_without_the_deployment_check_the_training_condition_comes_from_the_heldout_sets():
    """--no-deployment: a run trained on a deployment condition has that condition's rows in its held-out sets
    (same states, plants and noise); the other conditions are left out, not invented."""
    from tuning import deployment

    r = report(7.0, True)
    del r["deployment"]
    r["config"] = {"digital": json.loads(json.dumps(deployment.CONDITIONS["1khz_noise_1e-3"].describe()))}
    for which in ("before", "after"):
        r[which] |= {"digital_nominal": stats(9.0, 4.0, tv=100.0), "digital_uncertain": stats(10.0, 5.0, tv=200.0)}
    rows = fair_table.rows_of("sfftac", r, 1.0)
    continuous = {"continuous, nominal plant", "continuous, held-out plants"}
    assert {x["condition"] for x in rows} == continuous | {"1 kHz + noise 1e-3, nominal plant",
                                                           "1 kHz + noise 1e-3, held-out plants"}
    digital = next(x for x in rows if x["condition"] == "1 kHz + noise 1e-3, held-out plants")
    assert digital["mean_ise"] == 10.0 and digital["torque_variation_mean"] == 200.0
    r["config"]["digital"]["rate_hz"] = 500  # another training loop: no digital rows at all
    assert {x["condition"] for x in fair_table.rows_of("sfftac", r, 1.0)} == continuous
