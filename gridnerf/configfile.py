"""TOML presets <-> typed Config: parent chains, `--set section.key=value` overrides (range checks:
config_rules.validate, run on every Config made here).

A preset is a TOML file with one table a Config section ([scene], [field], [render], [occupancy],
[train], [visibility], [method]) and an optional top-level `parent = "name-or-path"`: the parent is
loaded first (a bare name is looked up like any preset, a relative path is taken from the child's folder)
and the child's keys override it, key by key. Every key is checked against the dataclass field types;
an unknown key is a ConfigError that names the key and the closest valid one.

Presets are found by path, or by bare name (`tiny`, `tiny.toml`) in, in order: ./configs,
the package's bundled `gridnerf/configs`, and the source tree's `configs/` (editable installs).
"""
from __future__ import annotations

import dataclasses
import difflib
import sys
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


from .config import Config, config_sections, field_types
from .config_rules import validate
from .errors import ConfigError

PARENT_KEY = "parent"
MAX_PARENT_DEPTH = 32


# --------------------------------------------------------------------------- preset lookup

def preset_dirs() -> list[Path]:
    """Folders searched for presets by bare name, in order."""
    here = Path(__file__).resolve().parent
    dirs = [Path.cwd() / "configs", here / "configs", here.parent / "configs"]
    out = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def available_presets() -> list[str]:
    names = []
    for d in preset_dirs():
        if d.is_dir():
            names += [p.stem for p in sorted(d.glob("*.toml")) if p.stem not in names]
    return names


def find_preset(spec: str | Path, base: Path | None = None) -> Path:
    """A preset file from a path (relative to `base`, else cwd) or a bare preset name."""
    spec_s = str(spec)
    p = Path(spec_s).expanduser()
    candidates = []
    if p.is_absolute():
        candidates.append(p)
    else:
        candidates.append((base / p) if base is not None else p)
    looks_like_name = "/" not in spec_s and "\\" not in spec_s
    if looks_like_name:
        name = spec_s if spec_s.endswith(".toml") else spec_s + ".toml"
        candidates += [d / name for d in preset_dirs()]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    names = available_presets()
    hint = ""
    close = difflib.get_close_matches(Path(spec_s).stem, names, n=1)
    if close:
        hint = f" (did you mean '{close[0]}'?)"
    elif names:
        hint = f" (presets: {', '.join(names)})"
    raise ConfigError(f"{spec_s}: config file or preset not found{hint}")


TOML_LIMIT = 16 << 20  # bytes of a config file


def _read_toml(path: Path) -> dict:
    from .files import UnsafeFile, read_regular

    try:
        text = read_regular(path, TOML_LIMIT).decode("utf-8")
    except UnsafeFile as e:
        raise ConfigError(f"{path}: {e} (a config file is at most 16 MB)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror if isinstance(e, OSError) else e})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {' '.join(str(e).split())}") from None


def _merge(base: dict, over: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_preset_dict(spec: str | Path, base: Path | None = None, _chain: tuple = ()) -> tuple[dict, Path]:
    """The merged raw dict of a preset and its parents (without the `parent` key), and its path."""
    path = find_preset(spec, base)
    if path in _chain:
        cycle = " -> ".join(str(p.name) for p in _chain + (path,))
        raise ConfigError(f"{path}: parent cycle ({cycle})")
    if len(_chain) >= MAX_PARENT_DEPTH:
        raise ConfigError(f"{path}: parent chain deeper than {MAX_PARENT_DEPTH}")
    raw = _read_toml(path)
    parent = raw.pop(PARENT_KEY, None)
    if parent is None:
        return raw, path
    if not isinstance(parent, str) or not parent:
        raise ConfigError(f"{path}: 'parent' must be a preset name or a path, not {parent!r}")
    try:
        parent_raw, _ = load_preset_dict(parent, path.parent, _chain + (path,))
    except ConfigError as e:
        if "parent cycle" in str(e):
            raise
        raise ConfigError(f"{path}: parent {parent!r}: {e}") from None
    return _merge(parent_raw, raw), path


# --------------------------------------------------------------------------- typed conversion

def valid_keys() -> list[str]:
    """Every 'section.key' a config accepts."""
    return [f"{s}.{k}" for s, cls in config_sections().items() for k in field_types(cls)]


def _closest(key: str, choices: list[str]) -> str:
    """A 'did you mean' for a near miss only (difflib's 0.6 similarity); else where every key is listed."""
    close = difflib.get_close_matches(key, choices, n=1)
    return f" (did you mean '{close[0]}'?)" if close else " (`gridnerf config --list` shows every key)"


def _unknown(where: str, key: str, choices: list[str]) -> ConfigError:
    return ConfigError(f"{where}unknown key '{key}'{_closest(key, choices)}")


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is list:
        (arg,) = typing.get_args(tp) or (Any,)
        return f"list[{getattr(arg, '__name__', str(arg))}]"
    return getattr(tp, "__name__", str(tp))


def coerce(value, tp, key: str, where: str = ""):
    """value checked (and int -> float widened) against the field type tp; ConfigError otherwise."""
    def bad():
        return ConfigError(f"{where}'{key}' must be {_type_name(tp)}, not {value!r} "
                           f"({type(value).__name__})")

    origin = typing.get_origin(tp)
    if origin is list:
        (arg,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, (list, tuple)):
            raise bad()
        try:
            return [coerce(v, arg, key, where) for v in value]
        except ConfigError:
            raise bad() from None
    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad()
        return value
    if tp is Any:
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise bad()
    return value


def config_from_dict(raw: dict, where: str = "") -> Config:
    """A validated Config from a {section: {key: value}} dict (missing keys take the defaults)."""
    prefix = f"{where}: " if where else ""
    sections = config_sections()
    kwargs = {}
    for name, value in raw.items():
        if name not in sections:
            if name == PARENT_KEY:
                continue
            raise _unknown(prefix, name, list(sections) + valid_keys())
        if not isinstance(value, dict):
            raise ConfigError(f"{prefix}'{name}' must be a table ([{name}]), not {value!r}")
        cls = sections[name]
        types = field_types(cls)
        vals = {}
        for k, v in value.items():
            if k not in types:
                raise _unknown(prefix, f"{name}.{k}", valid_keys())
            vals[k] = coerce(v, types[k], f"{name}.{k}", prefix)
        kwargs[name] = cls(**vals)
    cfg = Config(**kwargs)
    validate(cfg, where)
    return cfg


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def dumps(cfg: Config) -> str:
    import tomli_w  # only writers need it

    return tomli_w.dumps(config_to_dict(cfg))


def loads(text: str, where: str = "") -> Config:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: malformed TOML: {' '.join(str(e).split())}") from None
    return config_from_dict(raw, where)


def save_config(cfg: Config, path: Path) -> None:
    """Write the resolved config as TOML, atomically (tmp file + rename)."""
    from .files import atomic_write_bytes

    atomic_write_bytes(Path(path), dumps(cfg).encode("utf-8"))


def read_config(path: Path) -> Config:
    """A resolved config file (no parent chain), e.g. RUN/config.toml."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    raw = _read_toml(path)
    if PARENT_KEY in raw:
        raw = load_preset_dict(path)[0]
    return config_from_dict(raw, str(path))


# --------------------------------------------------------------------------- overrides

def _parse_value(text: str, tp):
    """A --set value: TOML syntax (1, 0.5, true, [1, 2], "x"); str fields take the text as is;
    list fields also accept a bare comma list (1,2,3); bool fields accept yes/no/on/off/1/0."""
    text = text.strip()
    if tp is str:
        if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
            return text[1:-1]
        return text
    if tp is bool:
        low = text.lower()
        table = {"true": True, "yes": True, "on": True, "1": True,
                 "false": False, "no": False, "off": False, "0": False}
        if low in table:
            return table[low]
    if typing.get_origin(tp) is list and not text.startswith("["):
        text = "[" + text + "]" if text else "[]"
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: let the type check reject it with the key's name


def apply_overrides(raw: dict, sets: list[str] | None) -> dict:
    """Apply ['section.key=value', ...] to a raw config dict (type-checked against the dataclasses)."""
    if not sets:
        return raw
    out = _merge(raw, {})
    sections = config_sections()
    keys = valid_keys()
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if key.count(".") != 1:
            raise _unknown("--set: ", key, keys)
        sec, k = key.split(".")
        if sec not in sections or k not in field_types(sections[sec]):
            raise _unknown("--set: ", key, keys)
        tp = field_types(sections[sec])[k]
        value = coerce(_parse_value(text, tp), tp, key, "--set: ")
        out.setdefault(sec, {})[k] = value
    return out


def parse_field_override(item: str, cls: type, where: str = "--set: ") -> tuple[str, Any]:
    """'key=value' for a field of the dataclass cls (no section): (key, value) parsed and type-checked
    as `--set` does for Config keys; ConfigError names the problem."""
    if "=" not in item:
        raise ConfigError(f"{where}{item!r}: expected key=value")
    key, text = (part.strip() for part in item.split("=", 1))
    types = field_types(cls)
    if key not in types:
        raise _unknown(where, key, sorted(types))
    return key, coerce(_parse_value(text, types[key]), types[key], key, where)


def resolve_config(spec: str | Path | None = None, sets: list[str] | None = None,
                   extra: dict | None = None) -> Config:
    """Preset (name or path; None = 'default') -> parents merged -> `extra` raw dict -> --set -> Config."""
    raw, path = load_preset_dict(spec or "default")
    if extra:
        raw = _merge(raw, extra)
    # Check the file's own keys first so that a typo names the file, not --set.
    config_from_dict(raw, str(path))
    return config_from_dict(apply_overrides(raw, sets), str(path) if not sets else "")


def config_diff(a: Config, b: Config, ignore: tuple[str, ...] = ()) -> list[str]:
    """'section.key: a -> b' for every key that differs (keys in `ignore` skipped)."""
    da, db = config_to_dict(a), config_to_dict(b)
    out = []
    for sec in da:
        for k in da[sec]:
            full = f"{sec}.{k}"
            if full in ignore:
                continue
            if da[sec][k] != db.get(sec, {}).get(k):
                out.append(f"{full}: {da[sec][k]!r} -> {db.get(sec, {}).get(k)!r}")
    return out
