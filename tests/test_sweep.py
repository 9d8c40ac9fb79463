"""Sweeps on Ray Tune: a tiny grid runs through a local Ray instance, resumes, reports failures."""

import json
import os
import re

import pytest

from geocbf_gym.train.rl import TrainConfig

# The scale extra (ray[tune]) is optional for users; .ci/run installs it, so there a missing Ray
# is a failure, not a skip.
ray = __import__("ray") if os.environ.get("CI") else pytest.importorskip("ray", reason="needs the scale extra")

from geocbf_gym.train import sweep  # noqa: E402  (only with ray installed)

BASE = TrainConfig(scenario="random", total_timesteps=256, n_envs=2, net_arch=[8], checkpoint_every=0)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_the_grid_is_every_point_validated_before_anything_runs(tmp_path):
    configs = sweep.grid(BASE, ["geocbf/PointMass3D-v0", "geocbf/Pendulum3D-v0"], ["ppo", "sac"], "both", [0, 1])
    assert len(configs) == 16 and len({c.name for c in configs}) == 16
    assert {c.shielded for c in configs} == {True, False} and all(c.total_timesteps == 256 for c in configs)
    with pytest.raises(ValueError, match="env_id"):
        sweep.grid(BASE, ["geocbf/Nope-v0"], ["ppo"], "on", [0])
    with pytest.raises(ValueError, match="shield"):
        sweep.grid(BASE, ["geocbf/PointMass3D-v0"], ["ppo"], "sometimes", [0])
    with pytest.raises(ValueError, match="repeated"):
        sweep.grid(BASE, ["geocbf/PointMass3D-v0"], ["ppo"], "on", [0, 0])


def test_a_sweep_that_cannot_start_is_refused_before_anything_is_written(tmp_path):
    # --cpus-per-trial 3 on a 2-core machine never started a trial (Ray waited forever, grid.json
    # and tune/ already written); a corrupt grid.json was a JSON error that named no file.
    configs = sweep.grid(BASE, ["geocbf/PointMass3D-v0"], ["ppo"], "on", [0])
    too_many = max(os.cpu_count(), 2) + 1
    with pytest.raises(ValueError, match=r"cpus_per_trial=\d+ is more than"):
        sweep.run_sweep(configs, tmp_path / "sweep", cpus_per_trial=too_many, verbose=0)
    assert not (tmp_path / "sweep").exists()
    (tmp_path / "old").mkdir()
    grid_file = tmp_path / "old" / "grid.json"
    grid_file.write_text('[{"config": {"env_id": "geocbf/Point')
    with pytest.raises(ValueError, match=re.escape(f"{grid_file} is not valid JSON")):
        sweep.run_sweep(configs, tmp_path / "old", verbose=0)
    assert [path.name for path in (tmp_path / "old").iterdir()] == ["grid.json"]


def test_trials_a_stopped_sweep_did_not_finish_are_listed_not_a_crash(tmp_path):
    # Ctrl-C ended in "TypeError: unsupported format string passed to NoneType.__format__" in
    # the report, with unfinished trials as rows of nulls.
    from types import SimpleNamespace

    metrics = {key: 1.0 for key in sweep._METRICS}

    def result(name, error=None, metrics=None):
        config = {"name": name, "env_id": "geocbf/PointMass3D-v0", "algorithm": "ppo", "shielded": True, "seed": 0}
        return SimpleNamespace(config={"trial": {"config": config}}, error=error, metrics=metrics)

    results = [result("done", metrics=metrics), result("stopped", metrics={"steps": None}), result("never")]
    result_ = sweep.collect(results, tmp_path)
    assert [row["run"] for row in result_.rows] == ["done"] and result_.unfinished == ["never", "stopped"]
    assert not result_.ok
    text = sweep.report(result_)
    assert "## Trials that did not finish" in text and "* `stopped`" in text and "| done |" in text


@pytest.mark.slow  # a local Ray instance and training trials
def test_a_tiny_sweep_runs_through_ray_and_resumes(tmp_path, local_ray):
    configs = sweep.grid(BASE, ["geocbf/PointMass3D-v0"], ["ppo"], "both", [0])
    result = sweep.run_sweep(configs, tmp_path, verbose=0)
    assert result.ok and [row["run"] for row in result.rows] == [c.name for c in sorted(configs, key=lambda c: c.name)]
    by_shield = {row["shielded"]: row for row in result.rows}
    assert by_shield[True]["violations"] == 0  # the shield's zero, counted over every training step
    assert by_shield[False]["violations"] > 0  # and the same run without it does violate
    for row in result.rows:
        assert row["steps"] >= 256 and (tmp_path / "runs" / row["run"] / "model.zip").exists()
    assert "PointMass3D-ppo-shielded-s0" in (tmp_path / "sweep.md").read_text()
    # Run again on the same folder: Tune restores the experiment and keeps the finished trials.
    again = sweep.run_sweep(configs, tmp_path, verbose=0)
    assert again.rows == result.rows
    assert json.loads((tmp_path / "sweep.json").read_text())["failures"] == []
    # A different grid on the same folder is refused, not mixed in.
    with pytest.raises(ValueError, match="different sweep"):
        sweep.run_sweep(sweep.grid(BASE, ["geocbf/PointMass3D-v0"], ["ppo"], "on", [5]), tmp_path, verbose=0)


def _failing_trial(params):
    if params["trial"]["config"]["seed"] == 1:
        raise RuntimeError("this trial fails on purpose")
    sweep.train_trial(params)


@pytest.mark.slow
def test_a_failed_trial_is_reported_not_hidden(tmp_path, local_ray):
    configs = sweep.grid(BASE, ["geocbf/SphericalPendulum-v0"], ["ppo"], "on", [0, 1])
    result = sweep.run_sweep(configs, tmp_path, trainable=_failing_trial, verbose=0)
    assert not result.ok
    assert result.failures == [("SphericalPendulum-ppo-shielded-s1", result.failures[0][1])]
    assert "fails on purpose" in result.failures[0][1]
    assert [row["run"] for row in result.rows] == ["SphericalPendulum-ppo-shielded-s0"]
    assert "## Failed trials" in (tmp_path / "sweep.md").read_text()
