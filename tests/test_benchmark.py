"""``geocbf benchmark``: a quick run measures every section and writes the Markdown report.

The numbers of a quick run are not the budget's (its sizes are tiny); the budget is read from a
full run (results/benchmarks.md).  Speed is never asserted here."""

import re

import pytest

from geocbf_gym.train import benchmark
from geocbf_gym.train.cli import main


@pytest.mark.slow  # a cold-compile subprocess (the start-up section) and a PPO run
def test_quick_benchmark_writes_every_section_with_the_targets(tmp_path, capsys):
    output = tmp_path / "benchmarks.md"
    assert main(["benchmark", "--quick", "--output", str(output)]) == 0
    report = output.read_text()
    for heading in (
        "## Targets",
        "## 1. One QP",
        "## 2. Batched QP",
        "## 3. Env step against Pendulum-v1",
        "## 4. Shield cost",
        "## 5. Native vector env",
        "## 6. PPO training throughput",
        "## 7. Manifold drift",
        "## 8. Start-up",
    ):
        assert heading in report, heading
    assert "cores" in report and "Machine:" in report
    # Every target row carries a measured number and a verdict.
    targets = report.split("## Targets")[1].split("## 1.")[0]
    rows = [line for line in targets.splitlines() if line.startswith("| ") and "budget" not in line]
    assert len(rows) == 15 and all(re.search(r"\| (yes|\*\*no\*\*) \|$", row) for row in rows)
    # The shielded training runs had no violation; the unshielded ones did.
    for line in report.split("## 6.")[1].split("## 7.")[0].splitlines():
        if line.startswith("| native") or line.startswith("| dummy"):
            shielded, unshielded = (int(x) for x in line.rsplit("|", 2)[1].split(","))
            assert shielded == 0 and unshielded > 0
    # The QP answers agree with the references to the documented tolerances.
    assert re.search(r"Clarabel reports solved .*; against quadprog \d\.\de-1[0-9]", report)


def test_sizes_quick_is_smaller_everywhere():
    full, quick = benchmark.Sizes(), benchmark.Sizes.quick()
    fields = ("record_steps", "env_steps", "vector_envs", "vector_steps", "shield_rounds", "ppo_steps", "drift_steps")
    for field in fields:
        assert getattr(quick, field) < getattr(full, field)
    assert full.batch_sizes == (1, 64, 1024, 8192)


def test_an_interleaved_ratio_is_immune_to_the_machine_slowing_down_between_runs():
    # The machine slows by 10 % per run (the k-th run of either kind takes 1.1^k times its
    # work); the shielded run's work is 1.3x the plain one's.  Measured one kind after the
    # other, the ratio would read 1.3 * 1.1^9 = 3.1; interleaved, each round's runs are one
    # run apart, so the ratio is 1.3 * 1.1, and the medians are of the same rounds.
    runs = iter(range(100))
    plain = lambda: 1e-5 * 1.1 ** next(runs)  # noqa: E731
    shielded = lambda: 1.3e-5 * 1.1 ** next(runs)  # noqa: E731
    plain_time, shielded_time, ratio = benchmark.interleaved_ratio(plain, shielded, 9)
    assert ratio == pytest.approx(1.3 * 1.1, rel=1e-12)
    assert plain_time == pytest.approx(1e-5 * 1.1**8) and shielded_time == pytest.approx(1.3e-5 * 1.1**9)
