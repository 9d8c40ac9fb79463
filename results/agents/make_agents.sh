#!/usr/bin/env bash
# The committed agents of results/agents/: sweeps of `geocbf sweep` (the scale extra), then
# their run folders copied here (config, summary, model, normalisation, monitor file; the
# TensorBoard logs and checkpoints stay in the sweep folders).  Evaluate them with
# `geocbf evaluate` (or `geocbf report`), which writes results/agents/README.md.
#
# On this machine (2 cores, two trials at a time) the five sweeps of the paper's three systems
# take about an hour and the free flyer's two about five minutes.  On a Ray
# cluster, SWEEP_ADDRESS=auto (or ray://host:port) sends the same trials there, as many at once
# as it has cores; SEEDS (the shielded residual PPO) and FEW_SEEDS (the rest) widen the grid.  A
# sweep interrupted mid-way resumes when this script is run again (Tune restores its folder).
set -euo pipefail
cd "$(dirname "$0")/../.."
geocbf=${GEOCBF:-geocbf}
out=${SWEEP_OUTPUT:-runs/agents-sweep}
seeds=${SEEDS:-0 1 2 3 4}
few_seeds=${FEW_SEEDS:-0 1 2}
residual="--residual-scale ${RESIDUAL_SCALE:-0.5}"
common="--checkpoint-every 0 ${SWEEP_ADDRESS:+--address $SWEEP_ADDRESS}"
paper="--envs geocbf/PointMass3D-v0 geocbf/SphericalPendulum-v0 geocbf/Pendulum3D-v0"

# Residual PPO on the CLF controller under the shield: the agents the report compares with the
# CLF min-norm + shield baseline.
$geocbf sweep $paper --algorithms ppo --shield on $residual --seeds $seeds --steps 300000 $common --output "$out/ppo-residual-shielded"
# The same without the shield: the unshielded contrast, a working tracker that violates.
$geocbf sweep $paper --algorithms ppo --shield off $residual --seeds $few_seeds --steps 300000 $common --output "$out/ppo-residual-unshielded"
# The constrained-RL baseline on the same residual: PPO-Lagrangian without the shield.
$geocbf sweep $paper --algorithms ppo-lagrangian --shield off $residual --seeds $few_seeds --steps 300000 $common --output "$out/ppo-lagrangian-residual"
# Plain PPO under the shield (no residual): what the residual is compared with.
$geocbf sweep $paper --algorithms ppo --shield on --seeds $few_seeds --steps 200000 $common --output "$out/ppo-shielded"
# SAC under the shield, on the residual (SAC runs about 100 steps/s here, so 15k steps).
$geocbf sweep $paper --algorithms sac --shield on $residual --seeds $few_seeds --steps 15000 $common --output "$out/sac-residual-shielded"
# The free flyer on SE(3): residual PPO with and without the shield, on a smaller residual and
# with less initial action noise (docs/guides/training.md: with the paper systems' s = 0.5 and
# std 1 the learner ended far below the controller it corrects).
flyer="--envs geocbf/FreeFlyer-v0 --residual-scale 0.1 --log-std-init -2"
$geocbf sweep $flyer --algorithms ppo --shield on --seeds $seeds --steps 150000 $common --output "$out/freeflyer-ppo-residual-shielded"
$geocbf sweep $flyer --algorithms ppo --shield off --seeds $few_seeds --steps 150000 $common --output "$out/freeflyer-ppo-residual-unshielded"

mkdir -p results/agents/sweeps
for sweep in "$out"/*/; do
  name=$(basename "$sweep")
  cp "$sweep/sweep.md" "results/agents/sweeps/$name.md"
  for run in "$sweep"/runs/*/; do
    target="results/agents/$(basename "$run")"
    rm -rf "$target"
    mkdir -p "$target"
    cp "$run"/config.json "$run"/summary.json "$run"/model.zip "$run"/normalization.json "$run"/monitor*.csv "$target/"
  done
done
