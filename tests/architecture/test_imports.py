"""The import graph of prowam's own modules has no cycle, and the LeRobot plugin imports no trainer.

Every ``import`` counts, at module level or inside a function (so a function-level import cannot
hide a cycle); only ``if TYPE_CHECKING:`` blocks are left out, since they never run. Lazy imports
that remain exist for start-up time alone (LeRobot's policy and dataset modules take seconds).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# importable name -> folder
PACKAGES = {
    "prowam_data": REPO / "prowam_data",
    "prowam_model": REPO / "prowam_model",
    "prowam_env": REPO / "prowam_env",
    "prowam_cli": REPO / "cli",
    "lerobot_policy_prowam": REPO / "plugins" / "lerobot_policy_prowam" / "lerobot_policy_prowam",
    "lerobot_env_prowam": REPO / "plugins" / "lerobot_env_prowam" / "lerobot_env_prowam",
}
TRAINERS = ("prowam_model.training", "prowam_model.progress.train", "prowam_model.wam.train")


def modules() -> dict[str, Path]:
    out = {}
    for name, root in PACKAGES.items():
        for path in sorted(root.rglob("*.py")):
            parts = [name, *path.relative_to(root).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(path: Path, known: set[str]) -> set[str]:
    """First-party modules that ``path`` imports anywhere (``from a import b`` counts a.b when it is a module)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in known else node.module)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return {m for m in found if m in known}


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(path, set(mods)) - {name} for name, path in mods.items()}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def dfs(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := dfs(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (cycle := dfs(node)) is not None:
            return cycle
    return None


def test_the_graph_is_read() -> None:
    edges = graph()
    assert "prowam_model.wam.model" in edges["prowam_model.wam.train"]
    assert "prowam_model.progress.model" in edges["lerobot_policy_prowam.modeling_prowam"]


def test_find_cycle_finds_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle() -> None:
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("plugin", ["lerobot_policy_prowam", "lerobot_env_prowam"])
def test_plugins_import_no_trainer(plugin: str) -> None:
    edges = graph()
    seen, todo = set(), [m for m in edges if m == plugin or m.startswith(plugin + ".")]
    while todo:  # everything the plugin imports, directly or not
        mod = todo.pop()
        if mod not in seen:
            seen.add(mod)
            todo.extend(edges[mod])
    assert not seen & set(TRAINERS), f"{plugin} reaches {sorted(seen & set(TRAINERS))}"
