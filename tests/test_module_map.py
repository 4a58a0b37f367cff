"""The module map: imports that run one way, and a library that names no flag.

* ``dadac_jax.core.delays``, ``dadac_jax.core.validation`` and ``dadac_jax.core.env_info``
  are leaves: they import nothing of the project;
* ``envs`` imports only those leaves of ``dadac_jax``;
* in ``dadac_jax`` only the assembly modules (``config``, where an env is
  made from its registered name, and ``policy``) import ``envs``;
* ``dadac_jax``'s modules import each other without a cycle;
* the library's error messages name options, not command-line flags
  (``experiments`` renders them as flags).
"""

import ast
import re
from pathlib import Path

import pytest

from dadac_jax.core import errors

ROOT = Path(__file__).resolve().parents[1]
LEAVES = {"dadac_jax.core.delays", "dadac_jax.core.validation", "dadac_jax.core.env_info"}
ASSEMBLY = {"dadac_jax.config", "dadac_jax.policy"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports(path: Path, top_level_only=False) -> set:
    """The project modules (``dadac_jax.*``, ``envs.*``) a file imports."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in ("dadac_jax", "envs"):
                found.add(name)
    modules = {module_name(p) for p in ROOT.glob("dadac_jax/*.py")} | {
        module_name(p) for p in ROOT.glob("envs/*.py")}
    return {n for n in found if n in modules and n != module_name(path)}


def files(package):
    return sorted((ROOT / package).glob("*.py"))


def test_leaves_import_nothing_of_the_project():
    for leaf in LEAVES:
        path = ROOT / (leaf.replace(".", "/") + ".py")
        assert project_imports(path) <= {"dadac_jax"}, (leaf, project_imports(path))


def test_envs_import_only_the_leaves():
    for path in files("envs"):
        theirs = {m for m in project_imports(path) if m.startswith("dadac_jax")}
        assert theirs <= LEAVES | {"dadac_jax"}, (path.name, theirs - LEAVES)


def test_only_the_assembly_modules_import_envs():
    importers = {module_name(p) for p in files("dadac_jax")
                 if any(m.split(".")[0] == "envs" for m in project_imports(p))}
    assert importers == ASSEMBLY


def test_the_library_has_no_import_cycle():
    graph = {module_name(p): {m for m in project_imports(p, top_level_only=True)
                              if m.startswith("dadac_jax.")}
             for p in files("dadac_jax")}
    state = {}

    def visit(node, path):
        if state.get(node) == "done":
            return
        assert state.get(node) != "open", f"import cycle: {' -> '.join(path + [node])}"
        state[node] = "open"
        for nxt in graph.get(node, ()):
            visit(nxt, path + [node])
        state[node] = "done"

    for node in graph:
        visit(node, [])


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]+")


def string_literals(path: Path):
    """Every string constant of a file that is not a docstring."""
    tree = ast.parse(path.read_text())
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            body = getattr(node, "body", [])
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                docstrings.add(id(body[0].value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


@pytest.mark.parametrize("path", files("dadac_jax") + files("envs"), ids=lambda p: p.name)
def test_library_messages_name_no_flag(path):
    flags = [(line, text) for line, text in string_literals(path) if FLAG.search(text)]
    assert not flags, f"{path.name}: command-line flags in library strings: {flags}"


def test_options_render_as_fields_in_the_library_and_as_flags_on_the_command_line():
    from experiments.run import cli_message

    e = errors.RunDirectoryError(f"continue it with {errors.option('resume', 'True', 'runs/x')} "
                                 f"or raise {errors.option('total_steps')}")
    assert str(e) == "continue it with resume=True or raise total_steps"
    assert cli_message(e) == "continue it with --resume runs/x or raise --steps"


def test_the_env_writes_exactly_the_info_fields_of_the_contract():
    import jax

    import dadac_envs as envs
    from dadac_jax.core import env_info

    required = {f.name for f in env_info.FIELDS if not f.optional}
    for kwargs, extra in (({}, set()),
                          ({"action_history": 2}, {"action_history", "next_action_history"}),
                          ({"record_delays": True}, {"obs_delay_sample", "action_delay_sample"})):
        env = envs.make("pendulum", obs_delay="gamma", **kwargs)
        state = env.reset(jax.random.PRNGKey(0))
        for s in (state, env.step(state, jax.numpy.zeros((1,)))):
            assert set(s.info) == required | extra, kwargs
    assert set(envs.STEP_INFO_KEYS) == {f.name for f in env_info.FIELDS if f.describes == "step"}
    assert env_info.at_next({"true_obs": 1, "next_true_obs": 2, "env_reward": 3}) == {
        "true_obs": 2, "env_reward": 3}
