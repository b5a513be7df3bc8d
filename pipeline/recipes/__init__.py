"""YAML recipes with inheritance, loaded into the frozen :class:`spslam.config.Config`.

The recipes live beside this module (``pipeline/recipes/NAME.yaml``, and the encoder pretraining
recipe in ``pretrain/``), so an installed package (``pip install .``, a wheel) carries them.

A recipe is a YAML mapping. ``inherit: NAME`` (a recipe name or a path relative to the file)
pulls in another recipe first; the child's keys override its parent's, deeply. ``--set a.b=c``
overrides come last; their values are parsed as YAML scalars. Recipes are read with
``yaml.safe_load`` only.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline.errors import RecipeError
from spslam.config import Config, ConfigError, from_dict, to_dict

RECIPES_DIR = Path(__file__).resolve().parent
"""The shipped recipes: this package's folder."""


def recipe_path(name_or_path: str) -> Path:
    """A recipe file: an existing path, or the name of a shipped recipe (:data:`RECIPES_DIR`)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    named = RECIPES_DIR / f"{name_or_path}.yaml"
    if named.exists():
        return named
    known = ", ".join(sorted(q.stem for q in RECIPES_DIR.glob("*.yaml")))
    raise RecipeError(f"{name_or_path}: no such recipe file or name (known: {known})")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise RecipeError(f"{path}: cannot parse recipe ({str(e).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise RecipeError(f"{path}: a recipe must be a mapping")
    return data


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise RecipeError(f"{path}: recipe inherits itself")
    data = _read_yaml(path)
    parent = data.pop("inherit", None)
    if parent is None:
        return data
    rel = path.parent / str(parent)
    is_file = rel.suffix in (".yaml", ".yml") and rel.exists()
    parent_path = rel if is_file else recipe_path(str(parent))
    return _merge(_resolve(parent_path, seen + (path,)), data)


def parse_overrides(overrides: list[str] | tuple[str, ...]) -> dict:
    """``["a.b=1", "c=x"]`` -> ``{"a": {"b": 1}, "c": "x"}``."""
    out: dict = {}
    for item in overrides:
        if "=" not in item:
            raise RecipeError(f"--set {item}: expected key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError:
            value = raw
        parts = key.strip().split(".")
        if not all(parts):
            raise RecipeError(f"--set {item}: '{key}' is not a config key")
        node = out
        for i, part in enumerate(parts[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                section = ".".join(parts[:i + 1])
                raise RecipeError(f"--set {item}: '{section}' was set to a value, not a section")
        node[parts[-1]] = value
    return out


def build_config(data: dict, source: str, cls: type = Config):
    try:
        return from_dict(data, cls)
    except ConfigError as e:
        raise RecipeError(f"{source}: {e}") from None


def load_recipe(name_or_path: str = "base", overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Resolve a recipe (with inheritance) and ``--set`` overrides into a Config."""
    path = recipe_path(name_or_path)
    data = _merge(_resolve(path), parse_overrides(overrides))
    return build_config(data, str(path))


def load_saved(path: Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Reload a resolved config saved by :func:`dump_config`, plus overrides."""
    data = _merge(_read_yaml(path), parse_overrides(overrides))
    return build_config(data, str(path))


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=True)


PRETRAIN_RECIPE = RECIPES_DIR / "pretrain" / "encoder.yaml"
"""The point-encoder pretraining recipe the shipped weights were trained with."""


def load_pretrain_recipe(path: str | Path | None = None,
                         overrides: list[str] | tuple[str, ...] = ()):
    """A :class:`spslam.pretrain.PretrainConfig` from a YAML file (default
    :data:`PRETRAIN_RECIPE`; no inheritance) and ``--set`` overrides."""
    from spslam.pretrain import PretrainConfig

    path = Path(path) if path is not None else PRETRAIN_RECIPE
    if not path.is_file():
        raise RecipeError(f"{path}: no such pretraining recipe file")
    data = _merge(_read_yaml(path), parse_overrides(overrides))
    return build_config(data, str(path), PretrainConfig)
