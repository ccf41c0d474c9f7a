"""configs/base.py is the one place a default lives (docs/method.md).

The package and experiment sources are parsed with `ast`: every config key path the code
reads (`config.train.steps`, `r.config.eval.render`, `cfg.label_samples` on a sub-config,
aliases such as `t = config.train; t.lr_grid`) must exist in base.get_config(), and no code may
supply its own default (`config.x.get("key", default)`, `getattr(config.x, "key", d)`,
`"key" in config.x`). Experiment configs may only change keys base.py has.
"""

from __future__ import annotations

import ast
import warnings
from pathlib import Path

import pytest

from panrecon_jax import pipeline
from panrecon_jax.config import base_defaults, config_to_dict, load_config
from panrecon_jax.workdir import write_json

REPO = Path(__file__).resolve().parents[1]
SOURCES = sorted([*(REPO / "panrecon_jax").rglob("*.py"), *(REPO / "experiments").glob("*.py")])
CONFIG_METHODS = {"get", "to_dict", "items", "keys", "values", "lock", "unlock", "to_json",
                  "to_json_best_effort", "copy_and_resolve_references", "update", "get_ref",
                  "unlocked", "ignore_type"}
ROOT_CALLS = {"load_config", "base_defaults", "get_config", "load_run_config"}


def key_paths(node: dict, prefix: tuple = (), *, groups_only: bool = False) -> set[tuple]:
    """Every key path of a nested dict (only those of sub-dicts with groups_only; () included)."""
    out = {prefix} if groups_only else set()
    for key, value in node.items():
        if isinstance(value, dict):
            out |= key_paths(value, prefix + (key,), groups_only=groups_only)
        if not groups_only:
            out.add(prefix + (key,))
    return out


def _sub_config_param(name: str) -> bool:
    """A parameter holding some sub-config: cfg, train_cfg, config_assoc, pcfg, ..."""
    return name != "config" and ("cfg" in name or name.startswith("config_"))


class ConfigReads(ast.NodeVisitor):
    """Collects (line, key path, root) for config reads and (line, text) for code defaults.

    root is () for a whole config, a tuple path for a known sub-config, None for a sub-config
    of unknown group (a function parameter such as `cfg`)."""

    def __init__(self, groups: set[tuple]):
        self.groups = groups  # key paths of base.py that are sub-configs
        self.reads: list[tuple[int, tuple, tuple | None]] = []
        self.defaults: list[tuple[int, str]] = []
        self.scopes: list[dict[str, tuple | None]] = [{}]

    # -- resolving an expression to a config node --------------------------------------------
    def _chain(self, node) -> tuple[tuple | None, tuple] | None:
        """(root, attribute names) when `node` is a config or an attribute chain on one."""
        names = []
        while isinstance(node, ast.Attribute):
            if node.attr == "config" and not (isinstance(node.value, ast.Name)
                                              and node.value.id == "jax"):
                return (), tuple(reversed(names))
            names.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name):
            if node.id == "config":
                return (), tuple(reversed(names))
            for scope in reversed(self.scopes):
                if node.id in scope:
                    return scope[node.id], tuple(reversed(names))
        if isinstance(node, ast.Call) and isinstance(node.func, (ast.Name, ast.Attribute)):
            func = node.func.id if isinstance(node.func, ast.Name) else node.func.attr
            if func in ROOT_CALLS:
                return (), tuple(reversed(names))
        return None

    def _resolve(self, node) -> tuple | None | bool:
        """The node's path (root + chain), None for an unknown sub-config, False if no config."""
        found = self._chain(node)
        if found is None:
            return False
        root, names = found
        if names and names[-1] in CONFIG_METHODS:
            return False
        return None if root is None else root + names

    # -- scopes ----------------------------------------------------------------------------
    def visit_FunctionDef(self, node):
        params = [a.arg for a in (*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs)]
        self.scopes.append({p: None for p in params if _sub_config_param(p)})
        self.generic_visit(node)
        self.scopes.pop()

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_Assign(self, node):
        self.generic_visit(node)
        path = self._resolve(node.value)
        for target in node.targets:  # an alias of a sub-config (`t = config.train`), not a value
            if isinstance(target, ast.Name) and (path is None or path in self.groups):
                self.scopes[-1][target.id] = path

    # -- reads -----------------------------------------------------------------------------
    def visit_Attribute(self, node):
        found = self._chain(node)
        if found is None:
            self.generic_visit(node)
            return
        root, names = found
        if names and names[-1] in CONFIG_METHODS:
            names = names[:-1]
        if names:
            self.reads.append((node.lineno, names, root))
        # the chain is one read: do not visit its inner attributes again

    def visit_Call(self, node):
        f = node.func
        if isinstance(f, ast.Attribute) and f.attr == "get" and self._resolve(f.value) is not False:
            self.defaults.append((node.lineno, ast.unparse(node)))
        if (isinstance(f, ast.Name) and f.id in ("getattr", "hasattr") and node.args
                and self._resolve(node.args[0]) is not False):
            self.defaults.append((node.lineno, ast.unparse(node)))
        self.generic_visit(node)

    def visit_Compare(self, node):  # "key" in config.x: a fallback for a missing key
        if (isinstance(node.left, ast.Constant) and isinstance(node.left.value, str)
                and any(isinstance(op, (ast.In, ast.NotIn)) for op in node.ops)
                and any(self._resolve(c) is not False for c in node.comparators)):
            self.defaults.append((node.lineno, ast.unparse(node)))
        self.generic_visit(node)


def problems_in(source: str, where: str, paths: set[tuple], groups: set[tuple]) -> list[str]:
    """Config keys read by `source` that base.py lacks, and code-side defaults."""
    v = ConfigReads(groups)
    v.visit(ast.parse(source))
    out = [f"{where}:{line}: supplies its own default: {text}" for line, text in v.defaults]
    for line, names, root in v.reads:
        if root is None:  # a sub-config of unknown group: the chain must exist under some node
            ok = any(p[-len(names):] == names for p in paths)
        else:
            ok = root + names in paths
        if not ok:
            full = "under an unknown group" if root is None else "config." + ".".join(root + names)
            out.append(f"{where}:{line}: reads config key {'.'.join(names)!r} ({full}), which "
                       "configs/base.py lacks")
    return out


@pytest.fixture(scope="module")
def base_paths() -> set[tuple]:
    return key_paths(base_defaults().to_dict())


@pytest.fixture(scope="module")
def base_groups() -> set[tuple]:
    return key_paths(base_defaults().to_dict(), groups_only=True)


def test_code_reads_only_keys_base_has_and_supplies_no_defaults(base_paths, base_groups):
    found = []
    for path in SOURCES:
        found += problems_in(path.read_text(), str(path.relative_to(REPO)), base_paths,
                             base_groups)
    assert not found, "\n".join(found)


def test_the_checker_finds_misspelt_keys_and_code_defaults(base_paths, base_groups):
    source = '''
def f(config, r, field_cfg):
    t = config.train
    a = t.stepz + config.train.steps + r.config.eval.protocol
    b = config.field.get("label_samples", 0) + field_cfg.label_samplez
    c = getattr(config.export, "path_scale", 1.0)
    if "render" not in config.eval:
        pass
    return field_cfg.label_samples + r.config.evil.protocol
'''
    found = problems_in(source, "x.py", base_paths, base_groups)
    assert any("'stepz'" in p and "config.train.stepz" in p for p in found)
    assert any("'label_samplez'" in p and "unknown group" in p for p in found)
    assert any("config.evil.protocol" in p for p in found)
    assert sum("supplies its own default" in p for p in found) == 3
    assert len(found) == 6, found  # the correct reads are not reported


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.py")), ids=lambda p: p.name)
def test_experiment_configs_only_change_keys_base_has(path, base_paths):
    config = load_config(str(path))
    extra = sorted(".".join(p) for p in key_paths(config.to_dict()) - base_paths)
    assert not extra, f"{path.name} adds keys configs/base.py lacks: {extra}"


def test_an_older_runs_config_is_completed_from_base_with_a_warning(tmp_path):
    stored = config_to_dict(load_config(str(REPO / "configs/smoke.py")))
    del stored["association"]["mask_cut_weight"], stored["export"]["path_scale"]
    stored["field"]["label_samples"] = 3  # a stored value is kept
    write_json(tmp_path / "config.json", stored)
    with pytest.warns(UserWarning, match="association.mask_cut_weight") as record:
        config = pipeline.load_run_config(tmp_path)
    assert "export.path_scale" in str(record[0].message)
    base = base_defaults()
    assert config.association.mask_cut_weight == base.association.mask_cut_weight
    assert config.export.path_scale == base.export.path_scale
    assert config.field.label_samples == 3 and config.data.test_every == 4
    write_json(tmp_path / "config.json", config_to_dict(config))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete config is loaded without a warning
        pipeline.load_run_config(tmp_path)
