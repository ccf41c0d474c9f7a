"""Loading experiment configs by path (for tests and the library); scripts use config_flags."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import ml_collections

from panrecon_jax.data.classes import ClassRegistry


def load_config(spec: str, overrides: dict | None = None) -> ml_collections.ConfigDict:
    """Load 'configs/x.py' or 'configs/x.py:arg', apply {'a.b': v} overrides, lock it."""
    path, _, arg = str(spec).partition(":")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: config file not found")
    module_spec = importlib.util.spec_from_file_location(f"panrecon_cfg_{path.stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    config = module.get_config(arg) if arg else module.get_config()
    config.lock()
    for key, value in (overrides or {}).items():
        set_key(config, key, value)
    return config


def set_key(config: ml_collections.ConfigDict, dotted: str, value) -> None:
    """Set 'a.b.c' on a locked config; a misspelt key is an error that names it."""
    node = config
    parts = dotted.split(".")
    for i, part in enumerate(parts[:-1]):
        if part not in node:
            raise KeyError(f"config has no key {'.'.join(parts[:i + 1])!r} (in {dotted!r})")
        node = node[part]
    if parts[-1] not in node:
        raise KeyError(f"config has no key {dotted!r}")
    try:
        node[parts[-1]] = value
    except TypeError:
        raise TypeError(f"config.{dotted} expects a {type(node[parts[-1]]).__name__}, got "
                        f"{type(value).__name__} {value!r}") from None


BASE_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "base.py"


def base_defaults() -> ml_collections.ConfigDict:
    """configs/base.py: the one place every default lives (docs/method.md)."""
    return load_config(str(BASE_CONFIG))


def complete_from_defaults(stored: dict, defaults: ml_collections.ConfigDict
                           ) -> tuple[ml_collections.ConfigDict, list[str]]:
    """A stored (older) config with every key it lacks taken from `defaults`; also the
    dotted keys it filled, so the caller can say which behaviour comes from today's defaults."""
    filled: list[str] = []

    def fill(node: dict, ref: dict, prefix: str) -> dict:
        out = dict(node)
        for key, value in ref.items():
            if key not in out:
                out[key] = value
                filled.append(prefix + key + (".*" if isinstance(value, dict) else ""))
            elif isinstance(value, dict) and isinstance(out[key], dict):
                out[key] = fill(out[key], value, f"{prefix}{key}.")
        return out

    return ml_collections.ConfigDict(fill(stored, defaults.to_dict(), "")), filled


def workdir_of(config: ml_collections.ConfigDict) -> Path:
    return Path(config.workdir) if config.workdir else Path("runs") / config.name


def class_registry(config: ml_collections.ConfigDict) -> ClassRegistry:
    return ClassRegistry.from_specs(config.data.classes)


def config_to_dict(config: ml_collections.ConfigDict) -> dict:
    return json.loads(config.to_json_best_effort())
