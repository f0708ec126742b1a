"""Configs: valid ones load with defaults filled; bad ones exit 2 with one sentence naming the
file, the line and the key."""

import subprocess
import sys

import pytest
import yaml
from conftest import CONFIGS

from pipeline import config
from pipeline.errors import InputError


@pytest.mark.parametrize("name", ["bouncing_330", "bouncing_258", "bending"])
def test_shipped_configs_load(name):
    cfg = config.load(CONFIGS / f"{name}.yaml")
    assert cfg["name"] == name
    # defaults are explicit after loading
    assert cfg["tank"]["glass_index"] == pytest.approx(1.5168)
    assert cfg["tracer"]["method"] in {"rk4", "dp45"}


def test_exponent_without_dot_is_a_number(tmp_path, default_config_text):
    f = tmp_path / "c.yaml"
    f.write_text(default_config_text.replace("D: 4.6e-10", "D: 3e-10"))
    assert config.load(f)["medium"]["D"] == 3e-10


def _edit(text: str, path: list, value) -> str:
    data = yaml.load(text, Loader=config._Loader)
    node = data
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return yaml.safe_dump(data, sort_keys=False)


_DELETE = object()

BAD = [
    # (key path, value, words the message must contain)
    (["medium", "D"], -1e-10, ["medium.D", "out of range", "[0"]),
    (["tank", "glass_index"], 0.9, ["tank.glass_index", "out of range", "[1.0, 2.5]"]),
    (["medium", "w_bottom"], 0.9, ["medium.w_bottom", "out of range", "0.85"]),
    (["medium", "model"], "magic", ["medium.model", "must be one of", "series"]),
    (["medium", "colour"], "blue", ["unknown key 'colour'", "medium", "allowed keys"]),
    (["tank", "inner_length"], 0.0, ["tank.inner_length", "out of range", "(0"]),
    (["tank", "liquid_height"], 0.5, ["tank.liquid_height", "above the tank wall"]),
    (["laser", "position"], [0.5, 0.05, 0.033], ["laser", "never enters the liquid"]),
    (["laser", "position"], [-0.05, 0.05, 0.12], ["laser", "never enters the liquid"]),
    (["laser", "position"], [0.1, 0.05, 0.033], ["laser.position", "inside the tank"]),
    (["laser", "direction"], [0.0, 0.0, 0.0], ["laser.direction", "non-zero"]),
    (["laser", "direction"], [1.0, 0.0], ["laser.direction", "list of 3"]),
    (["medium", "h0"], 0.2, ["medium.h0", "above the liquid surface"]),
    (["medium", "w_top"], 0.7, ["medium.w_top", "stable stratification"]),
    (["tank", "inner_width"], "wide", ["tank.inner_width", "type number"]),
    (["tracer", "method"], "euler", ["tracer.method", "rk4"]),
    (["tank"], _DELETE, ["missing required key 'tank'"]),
    (["name"], "bad name/with slash", ["name", "letters"]),
]


@pytest.mark.parametrize("path,value,words", BAD, ids=[".".join(b[0]) + f"={b[1]!r}"[:20] for b in BAD])
def test_bad_values_are_named(tmp_path, default_config_text, path, value, words):
    f = tmp_path / "bad.yaml"
    f.write_text(_edit(default_config_text, path, value))
    with pytest.raises(InputError) as exc:
        config.load(f)
    msg = str(exc.value)
    assert msg.startswith(f"{f}:"), msg
    for w in words:
        assert w in msg, (w, msg)
    assert msg.count("\n") == 0


def test_error_names_the_line(tmp_path, default_config_text):
    text = default_config_text.replace("  D: 4.6e-10", "  D: -4.6e-10")
    line = next(i + 1 for i, l in enumerate(text.splitlines()) if "D: -4.6e-10" in l)
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(InputError, match=rf"c.yaml:{line}: medium.D"):
        config.load(f)


def test_test_medium_with_n_below_one(tmp_path, default_config_text):
    text = _edit(default_config_text, ["medium"], {"model": "linear_n2", "n0": 1.05, "n_slope": -10.0})
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(InputError, match="n < 1"):
        config.load(f)


@pytest.mark.parametrize("text,words", [
    ("name: [unclosed\n", ["malformed YAML", ":2"]),  # reported where the parser gives up
    ("tank:\n  inner_length: 0.4\n bad_indent: 1\n", ["malformed YAML", ":3"]),
    ("- just\n- a list\n", ["YAML mapping"]),
    ("", ["YAML mapping"]),
])
def test_malformed_yaml(tmp_path, text, words):
    f = tmp_path / "m.yaml"
    f.write_text(text)
    with pytest.raises(InputError) as exc:
        config.load(f)
    for w in words:
        assert w in str(exc.value)


def test_missing_file():
    with pytest.raises(InputError, match="not found"):
        config.load("/nonexistent/c.yaml")


def test_cli_exit_code_2_without_traceback(tmp_path, default_config_text):
    f = tmp_path / "bad.yaml"
    f.write_text(_edit(default_config_text, ["medium", "D"], -1.0))
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "trace", str(f), "-o", str(tmp_path / "p.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "medium.D" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p.csv").exists()
