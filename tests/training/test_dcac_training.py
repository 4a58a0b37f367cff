"""DCAC through the real trainer on both env paths (the compiled pendulum and
Gymnasium's Pendulum-v1 on the host): the env is made with its packet ages,
the run logs and evaluates, ``experiments.evaluate`` replays the logged
evaluation, and a loaded policy acts on its env's own info (and names what
is missing without the ages). Bad delays are refused, exit 2, by name."""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest

import dadac_jax
from dadac_jax.core import delays
from tests.support.runs import TINY_FLAGS, cli_refusal, main, train_rows

STEPS = 200
#: A short total delay (1..2 steps): the trainer's wiring, not the maths
#: (test_dcac.py), is what runs here, and the chain of K = 2 compiles fast.
#: The delay is a Markov channel, so its wiring through the trainer, the
#: saved config and the loaded policy's env is tested on both paths too.
CHANNEL = "markov:fixed:1/fixed:2@0.9,0.1/0.5,0.5"
DELAY = ["--delay", CHANNEL]


@pytest.mark.slow
@pytest.mark.parametrize("env", ["pendulum", "gym:Pendulum-v1"])
def test_dcac_trains_evaluates_and_loads_on_both_env_paths(env, tmp_path, capsys):
    from experiments import evaluate

    flags = [f if f != "pendulum" else env for f in TINY_FLAGS]
    out = tmp_path / "run"
    assert main(*flags, *DELAY, "--algo", "dcac", "--steps", STEPS, "--out", out) == 0
    rows = train_rows(out)
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, STEPS]
    losses = [r["critic_loss"] for r in rows if r["kind"] == "train" and r.get("critic_loss")]
    assert losses and np.all(np.isfinite(losses))

    capsys.readouterr()
    assert evaluate.main([str(out), "--no-save"]) == 0
    shown = float(re.search(r"seed 0 \(PRNG seed \d+\): return (-?\d+\.\d)",
                            capsys.readouterr().out).group(1))
    assert shown == pytest.approx(evals[-1]["returns"][0], abs=0.06)

    policy = dadac_jax.load_policy(out)
    saved = json.loads((out / "config.json").read_text())["obs_delay"]
    assert saved["name"] == CHANNEL
    np.testing.assert_allclose(saved["transition"], [[0.9, 0.1], [0.5, 0.5]], atol=1e-7)
    assert policy.config.obs_delay == CHANNEL
    made = policy.make_env()
    if env.startswith("gym:"):  # a Markov channel has a link state
        assert made.obs_link in (0, 1) and made.action_link is None
    else:
        assert made.obs_delay == delays.get(CHANNEL)
    if env.startswith("gym:"):
        obs, info = made.reset(seed=0)
    else:
        state = made.reset(jax.random.PRNGKey(0))
        obs, info = state.obs, state.info
        np.testing.assert_array_equal(policy(state), policy.act(obs, info))
    assert "obs_action_age" in info and np.isfinite(np.asarray(policy.act(obs, info))).all()
    with pytest.raises(ValueError, match="obs_action_age"):
        policy.act(obs, {k: v for k, v in info.items() if k != "obs_action_age"})


@pytest.mark.parametrize("argv, says", [
    (["--delay", "uniform:0:2"], "--algo dcac needs every total delay .* at least 1 step; the "
                                 "total delay 'uniform:0:2\\+fixed:0' is 0 with probability 0.333"),
    (["--assumed-delay", "fixed:2"], "--assumed-delay does not apply to dcac"),
    (["--obs-delay-switch", "100:fixed:2"], "--obs-delay-switch does not apply to dcac"),
])
def test_what_dcac_cannot_take_is_refused_by_name(argv, says, capsys):
    from experiments import run

    said = cli_refusal(run.main, [*TINY_FLAGS, "--algo", "dcac", "--steps", "100", *argv], capsys)
    assert re.search(says, said), said
