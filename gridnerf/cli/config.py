"""`gridnerf config`: every config key with its type, default and meaning (--list, from the comments of
gridnerf/config.py), or a preset resolved through its parents and --set (as `train` would use it)."""
from __future__ import annotations

import ast
import dataclasses
import inspect
import typing

PLACEHOLDER = "<set by --data PATH or --scene NAME>"


def register(sub) -> None:
    p = sub.add_parser("config", help="list every config key, or show a preset resolved",
                       description="With --list: every key (section.key), its type, default and meaning. "
                                   "Otherwise the preset PRESET (default: default) with its parents and --set "
                                   "applied, as TOML: what `gridnerf train --config PRESET` would train.")
    p.add_argument("preset", nargs="?", metavar="PRESET", help="preset name (configs/NAME.toml) or TOML path")
    p.add_argument("--list", action="store_true", help="every key: type, default and one line of meaning")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], help="override a key (repeatable)")
    p.set_defaults(func=cmd_config)


def _comments(cls) -> dict[str, str]:
    """{field: its comment}: the one on the field's line, else the block of comment lines right above it."""
    lines, _ = inspect.getsourcelines(cls)
    body = ast.parse("".join(lines)).body[0].body  # the config classes are top level: no dedent needed
    out = {}
    for node in body:
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        line = lines[node.lineno - 1]
        text = ""
        if "#" in line:
            text = line.split("#", 1)[1].strip()
        else:
            block, k = [], node.lineno - 2
            while k >= 0 and lines[k].strip().startswith("#"):
                block.insert(0, lines[k].strip().lstrip("#").strip())
                k -= 1
            text = " ".join(block)
        out[node.target.id] = text
    return out


def _one_line(text: str, width: int = 110) -> str:
    text = " ".join(text.split())
    if len(text) <= width:
        return text
    cut = text[:width]
    stop = max(cut.rfind("; "), cut.rfind(". "), cut.rfind(": "))
    return (cut[:stop] if stop > width // 2 else cut.rsplit(" ", 1)[0]) + " ..."


def key_table() -> list[tuple[str, str, str, str]]:
    """(section.key, type, default as TOML, meaning) for every key a config accepts, in config.py's order."""
    from ..config import Config

    rows = []
    default = Config()
    for section in dataclasses.fields(Config):
        cls = type(getattr(default, section.name))
        notes = _comments(cls)
        types = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            value = getattr(getattr(default, section.name), f.name)
            tp = types[f.name]
            args = typing.get_args(tp)
            name = f"{tp.__origin__.__name__}[{args[0].__name__}]" if args else getattr(tp, "__name__", str(tp))
            rows.append((f"{section.name}.{f.name}", name, _toml(value), _one_line(notes.get(f.name, ""))))
    return rows


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def resolved_toml(preset: str | None, sets: list[str]) -> str:
    """The preset with parents and --set applied, as TOML, headed by where it came from. A preset that
    leaves scene.source to the command line shows it empty, with a note."""
    from ..configfile import dumps, load_preset_dict, resolve_config

    raw, path = load_preset_dict(preset or "default")
    open_source = not str(raw.get("scene", {}).get("source", "x")).strip()
    extra = {"scene": {"source": PLACEHOLDER}} if open_source else None
    cfg = resolve_config(preset, sets, extra)
    if open_source and cfg.scene.source == PLACEHOLDER:
        text = dumps(cfg).replace(f'source = "{PLACEHOLDER}"', f'source = ""  # {PLACEHOLDER[1:-1]}')
    else:
        text = dumps(cfg)
    return f"# {preset or 'default'}: {path}, resolved (parents and --set applied)\n{text}"


def cmd_config(args) -> int:
    from ..errors import ConfigError

    if args.list:
        if args.preset or args.set:
            raise ConfigError("--list shows every key's default: give it no PRESET or --set")
        rows = key_table()
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        for row in rows:
            print("  ".join(c.ljust(w) for c, w in zip(row[:3], widths)) + "  " + row[3])
        return 0
    print(resolved_toml(args.preset, args.set), end="")
    return 0
