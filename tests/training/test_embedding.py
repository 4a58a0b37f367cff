"""The docs/embedding.md snippet runs as written and the policy improves.

The snippet (user-written env and loop, only the learner and the replay from
this package) is executed from the markdown file itself, so the docs cannot
drift from working code.
"""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "embedding.md"


def snippet() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert blocks, f"no python block in {DOC}"
    return blocks[0]


def test_snippet_is_short():
    code = [l for l in snippet().splitlines() if l.strip() and not l.strip().startswith("#")]
    assert len(code) <= 50, len(code)


@pytest.mark.slow
def test_embedded_loop_learns():
    ns: dict = {}
    exec(compile(snippet(), str(DOC), "exec"), ns)
    learner, reset, step = ns["learner"], ns["reset"], ns["step"]
    trained = ns["learner_state"]
    untrained = learner.init(jax.random.key(0))
    for v in jax.tree.leaves(ns["metrics"]):
        assert np.all(np.isfinite(np.asarray(v)))

    @jax.jit
    def episode_return(params, key, n=64):
        env = jax.vmap(reset)(jax.random.split(key, n))

        def body(carry, _):
            env, obs, ret = carry
            action = learner.act(params, obs, key, deterministic=True)
            env, next_obs, reward, _ = jax.vmap(step)(env, action)
            return (env, next_obs, ret + reward), None

        (_, _, ret), _ = jax.lax.scan(body, (env, env["x"][:, None], jnp.zeros(n)), None, length=25)
        return jnp.mean(ret)

    before = float(episode_return(untrained.params, jax.random.key(7)))
    after = float(episode_return(trained.params, jax.random.key(7)))
    print(f"embedded loop: return {before:.2f} -> {after:.2f}")
    assert before < -10.0 < -5.0 < after
