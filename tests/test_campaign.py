"""rigctl campaign on Dask: its table reproducible from the seed whatever the workers, a
run that raises recorded, the cluster on loopback only, the uncertainty file checked."""

import csv
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from rigctl.campaign import (
    BATCH_BYTES,
    BATCH_MAX,
    IDENTIFICATION_FAILED,
    RUN_TICK_BYTES,
    commission,
    dask_client,
    drawn_scenario,
    draws,
    draws_per_task,
    load_uncertainty,
    run_campaign,
    run_one,
    write_outputs,
    write_table,
)
from rigctl.identify.fit import FITTED
from rigctl.identify.plan import load_experiment
from rigctl.params import ConfigError

CONTROLLERS = ("full", "gs_pi")


@pytest.fixture(scope="module")
def tiny(paper):
    return dataclasses.replace(
        paper, name="tiny", duration_s=2.5
    )  # 10 ticks past the 2 s the RMS leaves out


def raises_on_draw_1(sc, controller, draw, model):
    """A runner whose run of draw 1 raises (a module-level function: Dask pickles it)."""
    if draw.index == 1:
        raise RuntimeError(f"injected failure on draw 1 ({controller})")
    return run_one(sc, controller, draw, model)


def test_table_is_the_same_for_one_and_two_workers_on_a_loopback_cluster(tiny, tmp_path):
    uncertainty = load_uncertainty()
    tables = []
    for workers in (1, 2):
        with dask_client(workers) as client:
            rows = run_campaign(client, [tiny], CONTROLLERS, 3, 7, uncertainty, progress=False)
            info = client.scheduler_info()
        # the LocalCluster listens on loopback only
        addresses = [info["address"], *info["workers"]]
        assert len(addresses) == 1 + workers
        assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        write_table(rows, tmp_path / f"runs{workers}.csv")
        tables.append((tmp_path / f"runs{workers}.csv").read_bytes())
    with dask_client(2) as client:  # every run a task of its own: the same rows
        rows = run_campaign(client, [tiny], CONTROLLERS, 3, 7, uncertainty, progress=False,
                            batch=1)  # fmt: skip
    write_table(rows, tmp_path / "runs_one_by_one.csv")
    tables.append((tmp_path / "runs_one_by_one.csv").read_bytes())
    assert tables[0] == tables[1] == tables[2]
    assert len(rows) == 3 * len(CONTROLLERS)
    assert [(r["draw"], r["controller"]) for r in rows] == [
        (d, c) for d in range(3) for c in CONTROLLERS
    ]
    assert all(r["status"] == "ok" for r in rows)
    # the draws differ from one another, and each controller of a draw saw the same plant
    assert len({r["c_h_m3_per_pa"] for r in rows}) == 3
    assert rows[0]["c_h_m3_per_pa"] == rows[1]["c_h_m3_per_pa"]


def test_a_task_holds_at_most_batch_max_runs_and_batch_bytes_and_leaves_no_worker_idle(paper):
    runs = 4  # controllers
    assert draws_per_task(paper, runs, 200, 1) == BATCH_MAX // runs
    assert draws_per_task(paper, runs, 200, 4) == 50  # four tasks for four workers
    assert draws_per_task(paper, runs, 3, 2) == 2
    long = dataclasses.replace(paper, duration_s=3600.0)
    size = draws_per_task(long, runs, 200, 1)
    assert 1 <= size < BATCH_MAX // runs
    assert size * runs * long.ticks * RUN_TICK_BYTES <= BATCH_BYTES
    assert draws_per_task(dataclasses.replace(paper, duration_s=1e6), runs, 200, 1) == 1


def test_a_run_that_raises_is_a_failed_row_not_a_crashed_campaign(tiny, tmp_path):
    with dask_client(2) as client:
        rows = run_campaign(client, [tiny], CONTROLLERS, 3, 7, load_uncertainty(),
                            runner=raises_on_draw_1, progress=False)  # fmt: skip
    failed = [r for r in rows if r["status"] == "failed"]
    assert [(r["draw"], r["controller"]) for r in failed] == [(1, c) for c in CONTROLLERS]
    assert "RuntimeError: injected failure on draw 1" in failed[0]["error"]
    assert np.isnan(failed[0]["torque_rms_error_nm"]) and not failed[0]["stable"]
    assert all(r["status"] == "ok" for r in rows if r["draw"] != 1)
    doc = write_outputs(rows, tmp_path)
    assert doc["tiny"]["full"]["failed"] == 1 and doc["tiny"]["full"]["runs"] == 3
    assert doc["tiny"]["full"]["fraction_stable"] == pytest.approx(2 / 3)
    assert json.loads((tmp_path / "summary.json").read_text()) == doc
    assert (tmp_path / "hist_tiny.png").exists()


@pytest.fixture(scope="module")
def one_pass():
    """The default identification experiment at one pump speed (half its length)."""
    exp = load_experiment()
    return dataclasses.replace(exp, omega_p_rad_per_s=exp.omega_p_rad_per_s[:1])


def test_identify_designs_each_draws_controllers_on_the_model_fitted_to_its_plant(tiny, one_pass):
    with dask_client(2) as client:
        rows = run_campaign(client, [tiny], CONTROLLERS, 2, 7, load_uncertainty(),
                            progress=False, experiment=one_pass)  # fmt: skip
    assert all(r["status"] == "ok" for r in rows) and len(rows) == 2 * len(CONTROLLERS)
    for r in rows:  # the model is the plant's, not the nominal one the draw moved it from
        for name in ("k_m_per_v", "k_p_per_v", "c_h_m3_per_pa", "d_v_nm_s_per_rad"):
            fitted = r[f"model_{name}"] / getattr(tiny.model, name)  # the nominal model's 1
            assert fitted == pytest.approx(r[f"factor_{name}"], rel=0.02), name
    # both controllers of a draw share its model, and each row is what run_one gives with it
    # in this process (the fit and the run are pure functions of the draw)
    [draw0, _] = draws(load_uncertainty(), 2, 7)
    model = commission(tiny, draw0, one_pass)
    assert {r["model_k_m_per_v"] for r in rows[:2]} == {model.k_m_per_v}
    direct = run_one(tiny, CONTROLLERS[0], draw0, model)
    assert repr(direct) == repr(rows[0])
    assert set(FITTED) <= {k.removeprefix("model_") for k in rows[0]}


def test_an_identification_that_raises_fails_its_draws_runs_not_the_campaign(tiny, one_pass):
    no_pass = dataclasses.replace(one_pass, omega_p_rad_per_s=())  # no data: the fit raises
    with dask_client(1) as client:
        rows = run_campaign(client, [tiny], CONTROLLERS, 2, 7, load_uncertainty(),
                            progress=False, experiment=no_pass)  # fmt: skip
    assert [(r["draw"], r["controller"], r["status"]) for r in rows] == [
        (d, c, "failed") for d in range(2) for c in CONTROLLERS
    ]
    assert all(r["error"].startswith(IDENTIFICATION_FAILED + "ValueError") for r in rows), rows
    assert np.isnan(rows[0]["torque_rms_error_nm"])


def test_campaign_cli_with_identify_writes_the_fitted_models(tmp_configs, tmp_path):
    scenario, experiment = tmp_configs / "scenarios" / "tiny.toml", tmp_configs / "one.toml"
    scenario.write_text('[scenario]\nbase = "paper.toml"\nname = "tiny"\nduration_s = 2.5\n')
    text = (tmp_configs / "identify.toml").read_text()
    experiment.write_text(text.replace("omega_p_rad_per_s = [120.0, 170.0]",
                                       "omega_p_rad_per_s = [150.0]"))  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "rigctl.cli", "campaign", str(scenario), "--samples", "1",
         "--workers", "1", "--controllers", "full", "--identify", str(experiment),
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"designed on the model identified on each plant by {experiment}" in done.stdout
    assert "and the identifications included" in done.stdout
    with (tmp_path / "out" / "runs.csv").open() as f:
        [row] = list(csv.DictReader(f))
    assert row["status"] == "ok"
    assert float(row["model_k_m_per_v"]) == pytest.approx(float(row["k_m_per_v"]), rel=0.02)


def test_a_run_whose_simulation_raises_is_recorded_by_run_one(tiny):
    [draw] = draws({"c_h_m3_per_pa": 0.25}, 1, 0)
    row = run_one(tiny, "no_such_controller", draw)
    assert row["status"] == "failed" and "unknown controller" in row["error"]


def test_draws_depend_on_the_seed_and_stay_in_their_ranges(paper):
    u = load_uncertainty()
    a, b, c = draws(u, 50, 1), draws(u, 50, 1), draws(u, 50, 2)
    assert a == b and a != c
    assert draws(u, 60, 1)[:50] == a  # draw i depends on (seed, i) only
    factors = np.array([[f for _, f in d.factors] for d in a])
    assert factors.min() >= 0.75 and factors.max() <= 1.25 and factors.std() > 0.1
    sc = drawn_scenario(paper, a[0], "gs_pi")
    assert sc.controller_name == "gs_pi" and sc.model == paper.model  # the design stays nominal
    assert sc.plant.c_h_m3_per_pa == paper.plant.c_h_m3_per_pa * dict(a[0].factors)["c_h_m3_per_pa"]


def test_uncertainty_file_problems_name_file_and_key(tmp_path):
    bad = tmp_path / "u.toml"
    bad.write_text("[relative]\nc_h = 0.25\nk_p_per_v = 1.5\nj_v_kg_m2 = true\n[extra]\n")
    with pytest.raises(ConfigError) as exc:
        load_uncertainty(bad)
    text = str(exc.value)
    assert f"{bad}:relative.c_h: unknown plant parameter" in text
    assert f"{bad}:relative.k_p_per_v: expected a number in [0, 0.9], got 1.5" in text
    assert f"{bad}:relative.j_v_kg_m2: expected a number" in text
    assert f"{bad}:extra: unknown table" in text


def test_campaign_cli_refuses_bad_options_before_starting(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "rigctl.cli", "campaign", "configs/scenarios/paper.toml",
         "--samples", "2", "--controllers", "full,nope", "--out", str(tmp_path / "a" / "b")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert "--controllers: unknown controller 'nope'" in done.stderr
    assert "--out" in done.stderr and not (tmp_path / "a").exists()
    missing = tmp_path / "none.toml"
    done = subprocess.run(
        [sys.executable, "-m", "rigctl.cli", "campaign", "configs/scenarios/paper.toml",
         "--samples", "2", "--identify", str(missing), "--out", str(tmp_path / "c")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and str(missing) in done.stderr, done.stderr
    assert not (tmp_path / "c").exists()


def test_without_dask_the_campaign_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['distributed'] = None; from rigctl.cli import main; "
            f"sys.exit(main(['campaign', 'configs/scenarios/paper.toml', '--samples', '1', "
            f"'--out', {str(tmp_path / 'out')!r}]))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 2
    assert "pip install 'rigctl[campaign]'" in done.stderr
    assert not (tmp_path / "out").exists()
