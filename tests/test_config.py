"""configfile: TOML presets <-> typed Config, parent chains, --set overrides, range checks."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gridnerf.config import Config
from gridnerf.configfile import (apply_overrides, available_presets, config_diff, config_from_dict, dumps,
                                 find_preset, load_preset_dict, loads, read_config, resolve_config,
                                 save_config, valid_keys)
from gridnerf.config_rules import validate
from gridnerf.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- presets

@pytest.mark.parametrize("name", ["default", "tiny", "lego", "lego_dense", "lego_cpu", "demo", "lego_multires",
                                  "lego_quality"])
def test_shipped_presets_load(name):
    extra = {"scene": {"source": "spheres"}} if name.startswith("lego") else None
    cfg = resolve_config(name, extra=extra)
    assert isinstance(cfg, Config)
    validate(cfg)


def test_lego_quality_is_the_hash_grid_on_a_longer_schedule():
    src = {"scene": {"source": "spheres"}}
    fast, quality = resolve_config("lego", extra=src), resolve_config("lego_quality", extra=src)
    assert quality.field == fast.field and quality.field.encoding == "multires"
    assert quality.train.steps > 2 * fast.train.steps
    # the long schedule affords training samples as fine as the evaluation's; lego trains at half of that
    assert quality.render.train_step_divisions == quality.render.step_divisions
    assert fast.render.train_step_divisions < fast.render.step_divisions


def test_lego_presets_encodings():
    """lego is the hash grid (lego_multires its former name, the same settings); lego_dense and the CPU's
    lego_cpu keep the dense grid, with lego's render and occupancy settings."""
    src = {"scene": {"source": "spheres"}}
    lego, alias = resolve_config("lego", extra=src), resolve_config("lego_multires", extra=src)
    dense, cpu = resolve_config("lego_dense", extra=src), resolve_config("lego_cpu", extra=src)
    assert lego == alias and lego.field.encoding == "multires"
    assert dense.field.encoding == "dense" and cpu.field.encoding == "dense"
    assert lego.render.mlp_dtype == dense.render.mlp_dtype and lego.train.cuda_graph and dense.train.cuda_graph
    # the hash grid trains as Instant-NGP does (BENCHMARKS [E9]); lego_dense keeps its measured settings
    assert lego.render.train_jitter and lego.train.random_background and lego.field.density_activation == "exp"
    assert not dense.render.train_jitter and not dense.train.random_background
    assert dense.field.density_activation == "softplus"
    # lego_cpu trains as lego does (BENCHMARKS "CPU presets": 29.0 dB against 22.2 without)
    assert cpu.render.train_jitter and cpu.train.random_background and cpu.field.density_activation == "exp"
    assert resolve_config("demo").train.random_background


def test_lego_needs_data():
    with pytest.raises(ConfigError, match=r"lego\.toml.*scene\.source.*--data"):
        resolve_config("lego")


def test_preset_by_name_path_and_suffix(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not the repo: the bundled / source-tree presets must still be found
    a = find_preset("tiny")
    assert a.name == "tiny.toml" and a.is_file()
    assert find_preset("tiny.toml") == a
    assert find_preset(str(a)) == a
    assert "tiny" in available_presets()


def test_cwd_configs_shadow_bundled(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "configs" / "tiny.toml", "[train]\nsteps = 7\n")
    assert resolve_config("tiny").train.steps == 7


def test_missing_preset_names_closest(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"tinny: .*not found.*did you mean 'tiny'"):
        find_preset("tinny")


def test_tiny_is_small():
    cfg = resolve_config("tiny")
    assert cfg.scene.resolution <= 32 and cfg.field.resolution <= 32 and cfg.train.steps <= 500
    assert cfg.scene.source in ("sphere", "spheres")


# --------------------------------------------------------------------------- parents

def test_parent_chain_relative_to_child(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # cwd elsewhere must not matter for relative parents
    write(tmp_path / "base" / "a.toml", "[train]\nsteps = 10\nseed = 3\n[field]\nresolution = 20\n")
    write(tmp_path / "b.toml", 'parent = "base/a.toml"\n[train]\nsteps = 20\n')
    write(tmp_path / "sub" / "c.toml", 'parent = "../b.toml"\n[field]\nupsample_steps = [5]\n')
    cfg = resolve_config(tmp_path / "sub" / "c.toml")
    assert cfg.train.steps == 20 and cfg.train.seed == 3 and cfg.field.resolution == 20
    assert cfg.field.upsample_steps == [5]


def test_parent_by_preset_name(tmp_path):
    p = write(tmp_path / "mine.toml", 'parent = "tiny"\n[train]\nsteps = 11\n')
    cfg = resolve_config(p)
    assert cfg.train.steps == 11
    assert cfg.scene.resolution == resolve_config("tiny").scene.resolution


def test_parent_cycle_detected(tmp_path):
    write(tmp_path / "a.toml", 'parent = "b.toml"\n')
    write(tmp_path / "b.toml", 'parent = "c.toml"\n')
    write(tmp_path / "c.toml", 'parent = "a.toml"\n')
    with pytest.raises(ConfigError, match="parent cycle"):
        resolve_config(tmp_path / "a.toml")
    write(tmp_path / "self.toml", 'parent = "self.toml"\n')
    with pytest.raises(ConfigError, match="parent cycle"):
        resolve_config(tmp_path / "self.toml")


def test_missing_parent_names_child(tmp_path):
    p = write(tmp_path / "a.toml", 'parent = "nope.toml"\n')
    with pytest.raises(ConfigError, match=r"a\.toml: parent 'nope.toml'.*not found"):
        resolve_config(p)


def test_malformed_toml_names_file(tmp_path):
    p = write(tmp_path / "bad.toml", "[train\nsteps = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: malformed TOML"):
        resolve_config(p)


# --------------------------------------------------------------------------- keys and types

def test_unknown_key_in_file_names_key_and_closest(tmp_path):
    p = write(tmp_path / "a.toml", "[train]\nstpes = 10\n")
    with pytest.raises(ConfigError, match=r"a\.toml: unknown key 'train\.stpes' \(did you mean 'train\.steps'\?\)"):
        resolve_config(p)


def test_unknown_section_names_closest(tmp_path):
    p = write(tmp_path / "a.toml", "[trian]\nsteps = 10\n")
    with pytest.raises(ConfigError, match=r"unknown key 'trian' \(did you mean 'train'\?\)"):
        resolve_config(p)


def test_wrong_type_in_file(tmp_path):
    p = write(tmp_path / "a.toml", '[train]\nsteps = "many"\n')
    with pytest.raises(ConfigError, match=r"'train\.steps' must be int, not 'many'"):
        resolve_config(p)
    p = write(tmp_path / "b.toml", "[occupancy]\nenabled = 1\n")
    with pytest.raises(ConfigError, match=r"'occupancy\.enabled' must be bool"):
        resolve_config(p)
    p = write(tmp_path / "c.toml", '[field]\nupsample_steps = [1, "x"]\n')
    with pytest.raises(ConfigError, match=r"'field\.upsample_steps' must be list\[int\]"):
        resolve_config(p)


def test_int_widens_to_float_but_not_bool():
    cfg = config_from_dict({"train": {"lr_grid": 1}})
    assert cfg.train.lr_grid == 1.0 and isinstance(cfg.train.lr_grid, float)
    with pytest.raises(ConfigError):
        config_from_dict({"train": {"lr_grid": True}})
    with pytest.raises(ConfigError):
        config_from_dict({"train": {"steps": 2.0}})


@pytest.mark.parametrize("item, key, expected", [
    ("train.steps=123", ("train", "steps"), 123),
    ("train.lr_grid=0.5", ("train", "lr_grid"), 0.5),
    ("train.lr_grid=1", ("train", "lr_grid"), 1.0),
    ("train.lr_mlp=1e-3", ("train", "lr_mlp"), 1e-3),
    ("occupancy.enabled=false", ("occupancy", "enabled"), False),
    ("occupancy.enabled=yes", ("occupancy", "enabled"), True),
    ("scene.source=sphere", ("scene", "source"), "sphere"),
    ("scene.source='/a b/c'", ("scene", "source"), "/a b/c"),
    ("scene.source=123", ("scene", "source"), "123"),
    ("field.upsample_steps=[10, 20]", ("field", "upsample_steps"), [10, 20]),
    ("field.upsample_steps=10,20,30", ("field", "upsample_steps"), [10, 20, 30]),
    ("field.upsample_steps=[]", ("field", "upsample_steps"), []),
    ("train.device=cpu", ("train", "device"), "cpu"),
])
def test_set_parses_typed_values(item, key, expected):
    cfg = resolve_config("tiny", [item])
    value = getattr(getattr(cfg, key[0]), key[1])
    assert value == expected and type(value) is type(expected)


@pytest.mark.parametrize("item, message", [
    ("train.stpes=5", r"unknown key 'train\.stpes' \(did you mean 'train\.steps'\?\)"),
    ("trian.steps=5", r"unknown key 'trian\.steps' \(did you mean 'train\.steps'\?\)"),
    ("steps=5", r"unknown key 'steps' \(did you mean 'train\.steps'\?\)"),
    ("train.steps", r"expected section\.key=value"),
    ("train.steps=abc", r"'train\.steps' must be int, not 'abc'"),
    ("train.steps=1.5", r"'train\.steps' must be int, not 1\.5"),
    ("train.lr_grid=fast", r"'train\.lr_grid' must be float"),
    ("occupancy.enabled=maybe", r"'occupancy\.enabled' must be bool"),
    ("field.upsample_steps=a,b", r"'field\.upsample_steps' must be list\[int\]"),
])
def test_set_errors_name_the_key(item, message):
    with pytest.raises(ConfigError, match=message):
        resolve_config("tiny", [item])


def test_later_set_wins():
    assert resolve_config("tiny", ["train.steps=5", "train.steps=6"]).train.steps == 6


def test_valid_keys_cover_dataclasses():
    keys = valid_keys()
    for f in dataclasses.fields(Config):
        section = getattr(Config(), f.name)
        for g in dataclasses.fields(section):
            assert f"{f.name}.{g.name}" in keys


# --------------------------------------------------------------------------- ranges

@pytest.mark.parametrize("item, key", [
    ("train.steps=0", "train.steps"),
    ("train.steps=-5", "train.steps"),
    ("field.resolution=0", "field.resolution"),
    ("field.resolution=1", "field.resolution"),
    ("scene.resolution=0", "scene.resolution"),
    ("occupancy.resolution=1", "occupancy.resolution"),
    ("train.batch_rays=0", "train.batch_rays"),
    ("train.lr_grid=0", "train.lr_grid"),
    ("train.lr_mlp=-1e-3", "train.lr_mlp"),
    ("train.lr_decay=0", "train.lr_decay"),
    ("train.lr_decay=1.5", "train.lr_decay"),
    ("occupancy.decay=0", "occupancy.decay"),
    ("occupancy.decay=1.01", "occupancy.decay"),
    ("train.max_seconds=-1", "train.max_seconds"),
    ("train.lr_grid=nan", "train.lr_grid"),
    ("train.lr_grid=inf", "train.lr_grid"),
    ("train.device=gpu", "train.device"),
    ("scene.background=grey", "scene.background"),
    ("field.sh_degree=4", "field.sh_degree"),
    ("field.upsample_steps=[10, 10]", "field.upsample_steps"),
    ("render.step_divisions=0", "render.step_divisions"),
    ("scene.source=", "scene.source"),
])
def test_out_of_range_values(item, key):
    with pytest.raises(ConfigError, match=rf"'{key}' must be"):
        resolve_config("tiny", [item])


def test_initial_resolution_above_final():
    with pytest.raises(ConfigError, match="initial_resolution"):
        resolve_config("tiny", ["field.resolution=16", "field.initial_resolution=32"])


def test_range_error_in_file_names_file(tmp_path):
    p = write(tmp_path / "a.toml", "[train]\nsteps = -1\n")
    with pytest.raises(ConfigError, match=r"a\.toml: 'train\.steps' must be > 0, not -1"):
        resolve_config(p)


# --------------------------------------------------------------------------- round trip

def test_dumps_loads_round_trip(tmp_path):
    cfg = resolve_config("default", ["field.upsample_steps=[3, 9]", "occupancy.enabled=false",
                                     "scene.source=/some where/data"])
    assert loads(dumps(cfg)) == cfg
    save_config(cfg, tmp_path / "config.toml")
    assert read_config(tmp_path / "config.toml") == cfg
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_saved_config_is_complete(tmp_path):
    cfg = resolve_config("tiny")
    save_config(cfg, tmp_path / "c.toml")
    raw, _ = load_preset_dict(tmp_path / "c.toml")
    for key in valid_keys():
        sec, k = key.split(".")
        assert k in raw[sec], key


def test_config_diff():
    a = resolve_config("tiny")
    b = resolve_config("tiny", ["train.steps=999", "train.lr_grid=0.3"])
    assert config_diff(a, a) == []
    diff = config_diff(a, b)
    assert len(diff) == 2 and any(d.startswith("train.lr_grid") for d in diff)
    assert config_diff(a, b, ignore=("train.steps",)) == [d for d in diff if not d.startswith("train.steps")]


def test_apply_overrides_does_not_mutate():
    raw = {"train": {"steps": 3}}
    out = apply_overrides(raw, ["train.steps=4"])
    assert raw == {"train": {"steps": 3}} and out["train"]["steps"] == 4


def test_parse_field_override_types_keys_like_set():
    from dataclasses import dataclass

    from gridnerf.configfile import parse_field_override

    @dataclass
    class Small:
        steps: int = 3
        rate: float = 0.5
        name: str = "a"
        flag: bool = False

    assert parse_field_override("steps=12", Small) == ("steps", 12)
    assert parse_field_override(" rate = 2 ", Small) == ("rate", 2.0)
    assert parse_field_override("name=hello", Small) == ("name", "hello")
    assert parse_field_override("flag=yes", Small) == ("flag", True)
    for bad, needle in (("steps=", "must be int"), ("steps=1.5", "must be int"), ("stpes=1", "did you mean"),
                        ("steps", "expected key=value")):
        with pytest.raises(ConfigError, match=needle):
            parse_field_override(bad, Small)
