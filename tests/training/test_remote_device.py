"""A device delayed by nature (docs/remote_devices.md): its own reports pass
through the host wrapper exactly, simulated delays on top of it are
refused, and a run's estimated delay converges to the device's hidden one
from those reports alone (the page's program, run as written)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from dadac_jax.agent import delay_estimation  # noqa: E402
from dadac_jax.core.errors import ConfigError  # noqa: E402
from dadac_envs import host  # noqa: E402
from dadac_envs.gymnasium_delay import DelayedEnv  # noqa: E402

pytestmark = pytest.mark.xdist_group("remote_device")

DOC = Path(__file__).resolve().parents[2] / "docs" / "remote_devices.md"
K = 4


def _program() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 1, "remote_devices.md has one program"
    return blocks[0]


@pytest.fixture(scope="module")
def device_class():
    """``RemotePendulum`` as the page defines it (the program up to its run)."""
    code = _program()
    namespace: dict = {}
    exec(code[:code.index("fast = dadac_jax.presets.make")], namespace)
    return namespace["RemotePendulum"]


def test_the_device_reports_pass_through_folded_into_the_window(device_class):
    import gymnasium as gym

    class Tapped(gym.Wrapper):
        def __init__(self):
            super().__init__(device_class())
            self.infos = []

        def reset(self, **kw):
            obs, info = super().reset(**kw)
            self.infos.append(info)
            return obs, info

        def step(self, action):
            out = super().step(action)
            self.infos.append(out[-1])
            return out

    for bins_k in (K, 1):  # the window's K + 1 bins; K = 1 folds the 2-step delays into bin 1
        inner = Tapped()
        env = DelayedEnv(inner, reported_max_delay=bins_k)
        rng = np.random.default_rng(0)
        _, info = env.reset(seed=3)
        outs = [info]
        for t in range(250):
            obs, _, term, trunc, info = env.step(rng.uniform(-2, 2, (1,)).astype(np.float32))
            outs.append(info)
            np.testing.assert_array_equal(obs, inner.env.held)  # the device's own observation
            if term or trunc:
                break
        assert len(outs) == len(inner.infos) == 201  # Pendulum-v1's 200 steps, and the reset
        for got, sent in zip(outs, inner.infos):
            for key in ("obs_arrivals", "action_arrivals"):
                want = np.zeros(bins_k + 1, np.int64)
                for d, n in enumerate(sent[key]):
                    want[min(d, bins_k)] += n
                np.testing.assert_array_equal(got[key], want, err_msg=key)
            assert got["obs_age"] == sent["obs_age"] and got["action_age"] == sent["action_age"]
        totals = np.sum([o["obs_arrivals"] for o in outs], axis=0)
        assert totals.sum() >= 198 and np.count_nonzero(totals) == min(3, bins_k + 1)


def test_a_delay_on_top_of_the_device_and_half_a_report_are_refused(device_class):
    with pytest.raises(ConfigError, match="delayed by nature.*gamma"):
        host.HostEnvs(device_class, 2, "gamma", name="gym:RemotePendulum", reported_max_delay=K)
    with pytest.raises(ConfigError, match="reported_max_delay"):
        host.HostEnvs(device_class, 2, None, name="gym:RemotePendulum")

    class HalfReport(device_class):
        def _report(self, obs_packets, cmd_packets):
            info = super()._report(obs_packets, cmd_packets)
            del info["action_arrivals"]
            return info

    with pytest.raises(ConfigError, match="'obs_arrivals'.*not 'action_arrivals'"):
        host.HostEnvs(HalfReport, 2, None, name="gym:HalfReport", reported_max_delay=K)
    import gymnasium as gym
    with pytest.raises(ValueError, match="reports neither"):
        DelayedEnv(gym.make("Pendulum-v1"), reported_max_delay=K).reset(seed=0)
    with pytest.raises(ValueError, match="adds none"):
        DelayedEnv(device_class(), obs_delay=2, reported_max_delay=K)
    with pytest.raises(ValueError, match="packet_ages: an env delayed by nature"):
        DelayedEnv(device_class(), reported_max_delay=K, packet_ages=True)


@pytest.mark.slow
def test_the_estimate_converges_to_the_hidden_delay(device_class, capsys):
    namespace: dict = {}
    exec(_program(), namespace)  # trains, as the page shows
    rows = [r for r in namespace["metrics"] if r["kind"] == "train"]
    assert rows and all("delay_tv" not in r for r in rows)  # the truth is not known to the run
    hidden = delay_estimation.fold(np.convolve(device_class.OBS_PMF, device_class.ACTION_PMF), K)
    first, last = (np.asarray(rows[i]["delay_pmf"]) for i in (0, -1))
    tv_last = float(delay_estimation.total_variation(last, np.asarray(hidden)))
    tv_first = float(delay_estimation.total_variation(first, np.asarray(hidden)))
    assert tv_last < 0.04, (last, hidden)
    assert tv_last < tv_first or tv_first < 0.04
    assert "estimated total delay PMF" in capsys.readouterr().out
