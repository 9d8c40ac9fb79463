"""Training, evaluation and the command line (tiny runs; the committed agents come from the
sweeps of results/agents/make_agents.sh, each run's configuration in its config.json)."""

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geocbf_gym.train import evaluate
from geocbf_gym.train.cli import build_parser, main
from geocbf_gym.train.rl import TrainConfig, train


def _tiny(tmp_path, **overrides):
    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0",
        scenario="random",
        total_timesteps=512,
        n_envs=2,
        net_arch=[8],
        checkpoint_every=256,
        output=str(tmp_path),
        name="tiny",
        **overrides,
    )
    return train(config, progress_bar=False)


def summary_env_id(run) -> str:
    return json.loads((run / "config.json").read_text())["env_id"]


@pytest.mark.parametrize("vectorization", ["native", "dummy"])
def test_tiny_shielded_training_run_records_zero_violations_and_writes_its_files(tmp_path, vectorization):
    summary = _tiny(tmp_path, vectorization=vectorization)
    run = tmp_path / "tiny"
    assert summary["violations"] == 0 and summary["steps"] >= 512
    for name in ("config.json", "summary.json", "model.zip", "normalization.json", "monitor.monitor.csv"):
        assert (run / name).exists(), name
    assert list((run / "checkpoints").glob("*.zip"))
    assert list((run / "tensorboard").rglob("events.out.tfevents.*"))
    config = json.loads((run / "config.json").read_text())
    # Where the folder sat is not recorded (a run folder can move); its name is the folder's.
    assert config["shielded"] is True and "output" not in config and config["name"] == "tiny"
    header = json.loads((run / "monitor.monitor.csv").read_text().splitlines()[0].lstrip("#"))
    assert header["env_id"] == summary_env_id(run)


def test_a_run_folder_is_never_reused_unless_overwritten(tmp_path, capsys):
    # Training twice under one name overwrote the first run silently (and an interrupted second
    # run left its config.json beside the first run's model): now the second is refused, exit 2,
    # before it writes anything, and --overwrite replaces the whole folder.
    _tiny(tmp_path)
    run = tmp_path / "tiny"
    before = {path.name: path.stat().st_mtime_ns for path in run.iterdir()}
    argv = ["train", "--env", "geocbf/PointMass3D-v0", "--steps", "256", "--n-envs", "2", "--net-arch", "8"]
    argv += ["--checkpoint-every", "0", "--output", str(tmp_path), "--name", "tiny"]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "exists already" in error and "--overwrite" in error
    assert {path.name: path.stat().st_mtime_ns for path in run.iterdir()} == before
    (run / "stray.txt").write_text("a file of the old run")
    assert main([*argv, "--overwrite"]) == 0
    assert not (run / "stray.txt").exists() and not (run / "checkpoints").exists()
    assert json.loads((run / "config.json").read_text())["total_timesteps"] == 256
    assert not list(run.glob(".*partial*"))  # every file was renamed into place


def test_runs_started_in_the_same_instant_get_their_own_folders(tmp_path, monkeypatch):
    # Default names had one-second resolution: two runs started together shared a folder.
    from geocbf_gym.train import rl

    config = TrainConfig(env_id="geocbf/PointMass3D-v0", output=str(tmp_path))
    monkeypatch.setattr(TrainConfig, "default_name", lambda self: "same-instant")
    folders = {rl.claim_run_folder(config) for _ in range(3)}
    assert sorted(folder.name for folder in folders) == ["same-instant", "same-instant-1", "same-instant-2"]
    monkeypatch.undo()
    assert re.fullmatch(r"PointMass3D_random_ppo_shielded_s0_\d{8}-\d{6}-\d{6}", config.default_name())


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("net_arch", [-1], "net_arch"),
        ("net_arch", [64, 0], "net_arch"),
        ("checkpoint_every", -1, "checkpoint_every"),
        ("name", "../x", "name"),
        ("name", "a/b", "name"),
        ("name", "..", "name"),
        ("name", "", "name"),
        ("log_std_init", float("nan"), "log_std_init"),
        ("algorithm", "sac", "log_std_init is PPO's"),
    ],
)
def test_train_refuses_bad_values_before_writing_anything(tmp_path, field, value, message):
    # --net-arch -1 failed inside torch after config.json and the monitor file were written;
    # --net-arch 0 and --checkpoint-every -1 were accepted; --name ../x wrote outside --output.
    output = tmp_path / "runs"
    options = {"log_std_init": -1.0} if field == "algorithm" else {}  # SAC learns its own noise
    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0", total_timesteps=64, output=str(output), **options, **{field: value}
    )
    with pytest.raises(ValueError, match=message):
        train(config, progress_bar=False)
    assert not output.exists() and list(tmp_path.iterdir()) == []


def test_the_policy_starts_with_the_configured_action_noise(tmp_path):
    # One rollout and its updates move PPO's state-independent log std by a few 1e-2 at most.
    from stable_baselines3 import PPO

    _tiny(tmp_path, log_std_init=-1.5)
    log_std = PPO.load(tmp_path / "tiny" / "model.zip", device="cpu").policy.log_std.detach().numpy()
    np.testing.assert_allclose(log_std, -1.5, atol=0.1)
    assert json.loads((tmp_path / "tiny" / "config.json").read_text())["log_std_init"] == -1.5


def test_the_same_policy_unshielded_does_violate(tmp_path):
    # The contrast that makes the zero above mean something: a random-initialised policy without
    # the shield leaves the keep-in ball within a few hundred steps.
    summary = _tiny(tmp_path, shielded=False)
    assert summary["violations"] > 0


def test_native_vector_env_through_the_sb3_adapter_equals_dummy_vec_env_of_single_envs():
    """The SB3 view of the shielded native vector env (GymnasiumVecEnv) and SB3's DummyVecEnv of
    shielded single envs, each under VecSafetyStatistics and VecMonitor, same seeds and actions:
    the same observations, rewards, dones and per-env infos, across episode ends (1 s episodes)."""
    import dataclasses

    import gymnasium as gym

    from geocbf_gym.train.rl import make_vec_env

    env_id = "geocbf/SphericalPendulum-v0"
    env = gym.make(env_id).unwrapped
    scenario = dataclasses.replace(env.scenario_family.make(env.system, "paper-moving", None), horizon=1.0)
    n = 3
    native = make_vec_env(env_id, scenario, True, n, native=True, intervention_penalty=0.5)
    dummy = make_vec_env(env_id, scenario, True, n, native=False, intervention_penalty=0.5)
    for venv in (native, dummy):
        venv.seed(7)
    np.testing.assert_allclose(native.reset(), dummy.reset(), rtol=0, atol=1e-6)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(120):
        actions = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
        (obs_n, rew_n, done_n, infos_n), (obs_d, rew_d, done_d, infos_d) = native.step(actions), dummy.step(actions)
        np.testing.assert_allclose(obs_n, obs_d, rtol=0, atol=1e-6)  # float32 observations
        np.testing.assert_allclose(rew_n, rew_d, rtol=1e-6)
        np.testing.assert_array_equal(done_n, done_d)
        for info_n, info_d in zip(infos_n, infos_d):
            # Every entry, at every level, of the same type and value (the monitor's episode
            # return and time apart: float32 rewards summed, and wall-clock time).
            assert _entry_types(info_n) == _entry_types(info_d)
            for key in info_d.keys() - {"episode", "terminal_observation", "shield"}:
                np.testing.assert_allclose(info_n[key], info_d[key], rtol=0, atol=1e-12, err_msg=key)
            for key, value in info_d["shield"].items():
                if key == "active":
                    assert set(info_n["shield"][key]) == set(value)
                else:
                    np.testing.assert_allclose(info_n["shield"][key], value, rtol=0, atol=1e-9, err_msg=key)
            if "terminal_observation" in info_d:
                np.testing.assert_allclose(info_n["terminal_observation"], info_d["terminal_observation"], atol=1e-6)
                assert info_n["episode"]["l"] == info_d["episode"]["l"]
                assert info_n["episode"]["r"] == pytest.approx(info_d["episode"]["r"], rel=1e-5)
                ends += 1
    assert ends == 2 * n


def _entry_types(info: dict) -> dict:
    """The type of every entry of an info dict, nested dicts as dicts of their entries' types."""
    return {key: _entry_types(value) if isinstance(value, dict) else type(value) for key, value in info.items()}


def test_the_adapter_needs_same_step_autoreset():
    import gymnasium as gym

    from geocbf_gym.train.sb3_vector import GymnasiumVecEnv

    with pytest.raises(ValueError, match="SAME_STEP"):
        GymnasiumVecEnv(gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point"))


@pytest.mark.parametrize("native", [True, False])
def test_intervention_penalty_lowers_the_reward_by_the_documented_term(native):
    from geocbf_gym.train.rl import make_vec_env

    venvs = [
        make_vec_env("geocbf/PointMass3D-v0", "paper-static", True, 1, native=native, intervention_penalty=penalty)
        for penalty in (0.0, 2.0)
    ]
    for venv in venvs:
        venv.seed(0)
        venv.reset()
    limit = venvs[0].get_attr("action_limit")[0]
    toward = -np.array([[1.5, 0.0, 1.1]]) / np.linalg.norm([1.5, 0.0, 1.1])
    corrected = 0
    for _ in range(60):
        (_, r0, _, (info,)), (_, r1, _, _) = (venv.step(toward) for venv in venvs)
        correction = info["shield"]["correction"]
        corrected += correction > 0
        assert r1[0] == pytest.approx(r0[0] - 2.0 * (correction / limit) ** 2, rel=1e-6, abs=1e-7)
    assert corrected > 10  # the shield did correct, so the penalty was tested


@pytest.mark.parametrize("run", ["Pendulum3D-ppo-shielded-s0", "Pendulum3D-sac-residual-shielded-s0"])
def test_the_fast_deterministic_actor_gives_sb3_predicts_actions_exactly(run):
    from geocbf_gym.train.rl import deterministic_actor, load_agent

    model, _ = load_agent(Path("results/agents") / run)
    act = deterministic_actor(model)
    rng = np.random.default_rng(0)
    for scale in (0.1, 1.0, 5.0, 50.0):  # 50: far out, where PPO's mean is clipped to the box
        for obs in rng.normal(size=(50, model.observation_space.shape[0])) * scale:
            expected = model.predict(obs, deterministic=True)[0]
            action = act(obs)
            assert action.dtype == expected.dtype and np.array_equal(action, expected), (run, scale)
        # A batch (the evaluation's episodes at once): SB3's batched predict, exactly.
        batch = rng.normal(size=(30, model.observation_space.shape[0])) * scale
        expected = model.predict(batch, deterministic=True)[0]
        actions = act(batch)
        assert actions.shape == (30, *model.action_space.shape) and np.array_equal(actions, expected), (run, scale)


def test_evaluation_is_reproducible_for_a_fixed_seed(tmp_path):
    from geocbf_gym.train.rl import agent_policy

    _tiny(tmp_path)
    act = agent_policy(tmp_path / "tiny")
    first = evaluate.run_episode("geocbf/PointMass3D-v0", "random", 10_001, act, shielded=True)
    again = evaluate.run_episode("geocbf/PointMass3D-v0", "random", 10_001, act, shielded=True)
    assert first == again and first.violations == 0


def test_invalid_training_configuration_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="algorithm"):
        train(TrainConfig(algorithm="dqn", output=str(tmp_path)), progress_bar=False)
    with pytest.raises(ValueError, match="env_id"):
        train(TrainConfig(env_id="CartPole-v1", output=str(tmp_path)), progress_bar=False)


@pytest.mark.parametrize(
    "command", ["demo", "reproduce", "safety", "train", "sweep", "evaluate", "report", "benchmark", "compile"]
)
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "usage: geocbf" in text
    # Every option that takes a value says its default, once.
    subparser = build_parser()._subparsers._group_actions[0].choices[command]
    with_defaults = [
        a for a in subparser._actions if a.option_strings and a.default not in (None, True, False, argparse.SUPPRESS)
    ]
    flat = " ".join(text.split())  # argparse wraps long lines
    assert flat.count("default") >= len(with_defaults)
    assert "(default: (default" not in flat and flat.count("default: %") == 0


def test_progress_on_a_log_is_a_periodic_line_not_a_bar(capsys):
    from geocbf_gym.train.cli import _progress_lines

    assert list(_progress_lines(range(3), "runs", every=0.0)) == [0, 1, 2]
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(",")[0] for line in lines] == ["runs: 1/3 episodes", "runs: 2/3 episodes", "runs: 3/3 episodes"]
    assert list(_progress_lines(iter("ab"), "runs", every=3600.0)) == ["a", "b"]  # no length, no line yet
    assert capsys.readouterr().err == ""


def test_compile_fills_the_cache_for_the_envs_named_and_says_where(capsys):
    from geocbf_gym.systems.compilation import cache_directory

    assert main(["compile", "--env", "geocbf/PointMass3D-v0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("geocbf/PointMass3D-v0: ready in ") and lines[-1] == f"kernel cache: {cache_directory()}"
    assert len(lines) == 2
    with pytest.raises(SystemExit):
        main(["compile", "--env", "geocbf/Nowhere-v0"])  # argparse names the choices


def test_module_entry_point_runs():
    result = subprocess.run([sys.executable, "-m", "geocbf_gym", "--help"], capture_output=True, text=True, check=True)
    assert "reproduce" in result.stdout


def test_runs_of_one_variant_are_one_approach_with_curves_and_a_training_row_over_seeds(tmp_path):
    import matplotlib.image

    for seed in (0, 1):
        config = TrainConfig(
            env_id="geocbf/PointMass3D-v0",
            total_timesteps=2048,
            n_envs=2,
            vectorization="native",
            net_arch=[8],
            checkpoint_every=0,
            seed=seed,
            output=str(tmp_path / "sweep" / "runs"),  # found at any depth
            name=f"PointMass3D-ppo-shielded-s{seed}",
        )
        train(config, progress_bar=False)
    (approach,) = evaluate.find_approaches(tmp_path, "PointMass3D")
    assert approach.label == "PPO + shield" and approach.shielded and sorted(approach.runs) == [0, 1]
    assert evaluate.find_approaches(tmp_path, "Pendulum3D") == []
    figure = tmp_path / "curves.png"
    evaluate.learning_curves([approach], "PointMass3D", figure)
    image = matplotlib.image.imread(figure)
    assert image.shape[0] > 200 and image.shape[1] > 600
    assert "| PPO + shield | 0, 1 | 2 (native vector env) | 2,048 |" in evaluate.training_table([approach])
    # One monitor file for both envs: an episode of each.
    (monitor,) = tmp_path.glob("sweep/runs/PointMass3D-ppo-shielded-s0/monitor*.monitor.csv")
    assert len(monitor.read_text().splitlines()) - 2 == 2  # a JSON comment, the header, 2 episodes
    # The summary's returns are the monitor's episodes (raw rewards, not VecNormalize's).
    returns = [float(row.split(",")[0]) for row in monitor.read_text().splitlines()[2:]]
    summary = json.loads((monitor.parent / "summary.json").read_text())
    assert summary["episodes"] == 2
    assert summary["episode_return_mean"] == pytest.approx(np.mean(returns), rel=1e-5) and np.mean(returns) < 0

    # Runs that would be averaged wrongly are refused by name: a seed twice, a config that differs.
    import shutil

    runs = tmp_path / "sweep" / "runs"
    shutil.copytree(runs / "PointMass3D-ppo-shielded-s1", tmp_path / "PointMass3D-ppo-shielded-s1")
    with pytest.raises(ValueError, match="two runs of PointMass3D-ppo-shielded with seed 1"):
        evaluate.find_approaches(tmp_path, "PointMass3D")
    shutil.rmtree(tmp_path / "PointMass3D-ppo-shielded-s1")
    config_file = tmp_path / "sweep" / "runs" / "PointMass3D-ppo-shielded-s1" / "config.json"
    config_file.write_text(json.dumps(json.loads(config_file.read_text()) | {"learning_rate": 1e-3}))
    with pytest.raises(ValueError, match="learning_rate"):
        evaluate.find_approaches(tmp_path, "PointMass3D")


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One finished tiny PointMass3D run, named as an agent run, to copy."""
    root = tmp_path_factory.mktemp("finished")
    _tiny(root)
    return root / "tiny"


def _corrupt(run, how: str) -> None:
    config_file = run / "config.json"
    config = json.loads(config_file.read_text())
    if how == "normalisation of the wrong size":  # a free-flyer run with a point mass's statistics
        config_file.write_text(json.dumps(config | {"env_id": "geocbf/FreeFlyer-v0", "scenario": "inspection"}))
        return
    edits = {
        "truncated config.json": lambda: config_file.write_text(config_file.read_text()[:40]),
        "config.json is a list": lambda: config_file.write_text("[]"),
        "an unexpected key": lambda: config_file.write_text(json.dumps(config | {"gamma": 0.9})),
        "algorithm a2c": lambda: config_file.write_text(json.dumps(config | {"algorithm": "a2c"})),
        "a string residual_scale": lambda: config_file.write_text(json.dumps(config | {"residual_scale": "0.5"})),
        "sac on a ppo model": lambda: config_file.write_text(json.dumps(config | {"algorithm": "sac", "n_envs": 1})),
        "truncated model.zip": lambda: (run / "model.zip").write_bytes((run / "model.zip").read_bytes()[:500]),
        "no model.zip": lambda: (run / "model.zip").unlink(),
        "no summary.json": lambda: (run / "summary.json").unlink(),
    }
    edits[how]()


@pytest.mark.parametrize(
    "how",
    [
        "normalisation of the wrong size",
        "truncated config.json",
        "config.json is a list",
        "an unexpected key",
        "algorithm a2c",
        "a string residual_scale",
        "sac on a ppo model",
        "truncated model.zip",
        "no model.zip",
        "no summary.json",
    ],
)
def test_evaluate_checks_every_run_before_it_writes_anything(tmp_path, finished_run, capsys, how):
    # A good point-mass run and a bad run of a later system: the bad one was found after the
    # first system's figures were in --output (and some were a traceback, exit 1, or a run
    # skipped silently).  Now each is exit 2 naming the file, with --output as it was.
    import shutil

    agents, output = tmp_path / "agents", tmp_path / "report"
    shutil.copytree(finished_run, agents / "PointMass3D-ppo-shielded-s0")
    system = "FreeFlyer" if how == "normalisation of the wrong size" else "PointMass3D"
    bad = agents / f"{system}-ppo-other-s0"
    shutil.copytree(finished_run, bad)
    _corrupt(bad, how)
    output.mkdir()
    (output / "README.md").write_text("the committed report")
    assert main(["evaluate", "--agents", str(agents), "--output", str(output), "--episodes", "1"]) == 2
    assert str(bad) in capsys.readouterr().err
    assert [path.name for path in output.iterdir()] == ["README.md"]
    assert (output / "README.md").read_text() == "the committed report"
    assert [path.name for path in tmp_path.iterdir()] == ["agents", "report"]  # no staging folder left


def test_two_variants_of_one_kind_are_two_approaches_with_labels_of_their_own(tmp_path, finished_run, capsys):
    # Two folders of one kind (here the same run twice, as two settings of one learner would be)
    # were both "PPO + shield": their episodes were pooled into one approach, and the report
    # failed on arrays of two lengths.  Now each keeps its variant in its label.
    import shutil

    agents = tmp_path / "agents"
    for variant in ("ppo-shielded-quiet", "ppo-shielded-loud"):
        shutil.copytree(finished_run, agents / f"PointMass3D-{variant}-s0")
    labels = sorted(approach.label for approach in evaluate.find_approaches(agents, "PointMass3D"))
    assert labels == ["PPO + shield (ppo-shielded-loud)", "PPO + shield (ppo-shielded-quiet)"]
    assert main(["evaluate", "--agents", str(agents), "--output", str(tmp_path / "report"), "--episodes", "1"]) == 0
    report = (tmp_path / "report" / "README.md").read_text()
    assert "PPO + shield (ppo-shielded-loud)" in report and "PPO + shield (ppo-shielded-quiet)" in report


@pytest.mark.slow  # two fresh worker processes import torch, SB3 and the package
def test_evaluation_in_worker_processes_gives_the_serial_results(tmp_path, finished_run):
    # geocbf report evaluates in one process per core: every episode is seeded, so the same numbers.
    import shutil

    shutil.copytree(finished_run, tmp_path / "PointMass3D-ppo-shielded-s0")
    approaches = evaluate.find_approaches(tmp_path, "PointMass3D")
    serial = evaluate.evaluate_system("geocbf/PointMass3D-v0", approaches, 2)
    pool = evaluate.evaluation_pool(2)
    try:
        parallel = evaluate.evaluate_system("geocbf/PointMass3D-v0", approaches, 2, pool=pool)
    finally:
        pool.shutdown()
    assert parallel == serial and set(serial) == {"PPO + shield", "CLF min-norm", "CLF min-norm + shield"}
    assert evaluate.evaluation_pool(1) is None


def test_evaluate_writes_into_a_folder_of_its_own_by_default():
    args = build_parser().parse_args(["evaluate"])
    assert Path(args.output) != Path(args.agents) == Path("results/agents")


def _episode(episode_return):
    return evaluate.Episode(1000, episode_return, 0, 0.1, 0.1, 0.5, 0, 0)


def test_intervals_are_student_t_over_seeds_and_the_comparison_is_paired():
    scipy_stats = pytest.importorskip("scipy.stats")
    for n in (2, 3, 5, 10, 31):
        assert evaluate._t975(n) == pytest.approx(scipy_stats.t.ppf(0.975, min(n - 1, 30)), abs=1e-3)
    assert evaluate.interval([1.0, 2.0, 3.0]) == f"2 ± {4.303 * 1.0 / np.sqrt(3):.2g}"
    baseline = [-2.0, -4.0, -6.0]  # three random episodes
    gaps = {0: 0.5, 1: 1.0, 2: 1.5, 3: 0.0, 4: 2.0}  # each seed's mean gap to the baseline
    results = {
        "PPO residual + shield": {
            seed: {"random": [_episode(b + gap + noise) for b, noise in zip(baseline, (-0.3, 0.0, 0.3))]}
            for seed, gap in gaps.items()
        },
        evaluate.BASELINE: {0: {"random": [_episode(b) for b in baseline]}},
    }
    ((label, gap, half, n),) = evaluate.comparison(results)
    values = np.array(list(gaps.values()))
    assert label == "PPO residual + shield" and n == 5
    assert gap == pytest.approx(values.mean()) and half == pytest.approx(2.776 * values.std(ddof=1) / np.sqrt(5))
    assert "better, beyond the interval" in evaluate._comparison_text(results)


def _train_config_from(argv):
    import dataclasses

    args = build_parser().parse_args(["train", *argv])
    return TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})


def test_the_train_command_line_is_the_train_config():
    # Every field is an option with the field's default, so the two cannot drift apart.
    assert _train_config_from([]) == TrainConfig()
    argv = ["--env", "geocbf/Pendulum3D-v0", "--no-shield", "--steps", "2_000", "--net-arch", "32", "16"]
    argv += ["--learning-rate", "1e-3", "--name", "run", "--intervention-penalty", "0.5", "--vectorization", "native"]
    config = _train_config_from(argv)
    expected = TrainConfig(
        env_id="geocbf/Pendulum3D-v0",
        shielded=False,
        total_timesteps=2000,
        net_arch=[32, 16],
        learning_rate=1e-3,
        name="run",
        intervention_penalty=0.5,
        vectorization="native",
    )
    assert config == expected
    assert _train_config_from(["--no-shielded"]).shielded is False and _train_config_from(["--shield"]).shielded


def test_every_train_config_field_is_documented_in_the_help(capsys):
    import dataclasses

    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    text = capsys.readouterr().out
    for field in dataclasses.fields(TrainConfig):
        option = "--" + field.name.replace("_", "-")
        assert option in text, option
    assert "Adam step size" in text and "``" not in text and ":class:" not in text


@pytest.mark.slow  # four trainings and their evaluation
def test_the_report_evaluates_every_seed_against_the_baselines(tmp_path):
    agents = tmp_path / "agents"
    for seed in (0, 1):
        for shielded in (True, False):
            name = f"PointMass3D-ppo-residual-{'shielded' if shielded else 'unshielded'}-s{seed}"
            train(
                TrainConfig(
                    env_id="geocbf/PointMass3D-v0",
                    shielded=shielded,
                    residual_scale=0.5,
                    total_timesteps=512,
                    n_envs=2,
                    net_arch=[8],
                    checkpoint_every=0,
                    seed=seed,
                    output=str(agents),
                    name=name,
                ),
                progress_bar=False,
            )
    text = evaluate.main(agents, tmp_path / "report", episodes=2)
    rows = {tuple(cell.strip() for cell in line.split("|")[1:3]): line for line in text.splitlines()}
    for label in ("PPO residual + shield", "PPO residual", "CLF min-norm", "CLF min-norm + shield"):
        for scenarios in ("random", "paper-static", "paper-moving"):
            assert (label, scenarios) in rows
    # seeds, episodes per seed, violating steps
    assert rows[("PPO residual + shield", "random")].split("|")[3:6] == [" 2 ", " 2 ", " 0 "]
    assert rows[("CLF min-norm + shield", "random")].split("|")[3:6] == [" 1 ", " 2 ", " 0 "]
    assert int(rows[("PPO residual", "paper-static")].split("|")[5].replace(",", "")) > 0  # unshielded violates
    # The active rows: an unshielded approach has none; the shielded CLF controller on the paper's
    # static scenario leans on the keep-out sphere's barrier row (slot 1).
    assert rows[("PPO residual", "random")].split("|")[9].strip() == "–"
    assert "cbf:1 " in rows[("CLF min-norm + shield", "paper-static")].split("|")[9]
    assert "* PPO residual + shield: " in text and "over 2 seeds" in text
    for name in ("README.md", "PointMass3D-learning-curves.png", "PointMass3D-agent.png"):
        assert (tmp_path / "report" / name).exists()
    assert "No agent runs" in text  # the other two systems


def test_the_active_rows_are_shares_of_every_step_most_active_first():
    from geocbf_gym.train.rollout import Episode

    def episode(active):
        return Episode(500, 0.0, 0, 1.0, 1.0, 0.1, 0, 0, active=active)

    episodes = [episode({"energy": 400, "cbf:0": 380, "cbf:3": 4}), episode({"energy": 430, "cbf:0": 386})]
    # 830 and 766 of 1,000 steps; cbf:3's 4 steps (0.4%) are below the 0.5% shown.
    assert evaluate.active_rows(episodes, 1000) == "energy 0.83, cbf:0 0.77"
    assert evaluate.active_rows([episode({})], 500) == "–"
