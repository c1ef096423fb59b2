"""The steering tables' plots: each table draws from rows shaped as steering_tables writes them."""

import pytest

from dreamsteer_jax.eval import table_plots


def _row(method, obj, rate, **extra):
    return {"method": method, "object": obj, "trials": 10, "rate": rate, "ci95": [max(0.0, rate - 0.1), rate + 0.1],
            **extra}


@pytest.mark.parametrize("name", table_plots.TABLES)
def test_each_table_draws_a_png(tmp_path, name):
    pytest.importorskip("matplotlib")
    if name == "proposal_count":
        rows = [_row(m, "mustard", 0.1 * i, k=k) for m in ("policy+steer", "full") for i, k in enumerate((1, 3, 5))]
        rows.append(_row("policy+steer (rerun)", "mustard", 0.2, k=3))  # a one-point series: an error bar
    else:
        contact = {"contact_rate": 0.3, "contact_ci95": [0.2, 0.4]}
        rows = [_row(m, o, 0.2, **contact) for m in ("policy", "full") for o in ("phone", "mustard")]
        rows += [_row(m, "average", 0.2) for m in ("policy", "full")]
    path = tmp_path / f"{name}.png"
    table_plots.plot_table(name, rows, {"paper": {"policy": 0.24, "full": 0.66}}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_unknown_table_is_refused_by_name():
    with pytest.raises(ValueError, match=r"name expected one of .*got 'ood'"):
        table_plots.plot_table("ood", [], {}, "x.png")


def test_a_rate_a_rounding_error_outside_its_interval_still_draws(tmp_path):
    pytest.importorskip("matplotlib")
    # Wilson's upper bound for 200 of 200 came out as 0.9999999999999999 (session 39's Table 3 oracle_all)
    rows = [_row("oracle_all", o, 1.0, contact_rate=1.0, contact_ci95=[0.981, 0.9999999999999999])
            for o in ("sponge", "average")]
    path = tmp_path / "if.png"
    table_plots.plot_table("instruction_following", rows, {}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
