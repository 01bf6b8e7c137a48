"""Loading and validating calibration/robot.toml."""

import re

import pytest

from navigator.errors import InputError
from navigator.robot.config import DEFAULT_PATH, load_config


def test_default_robot_config_maps_the_four_dofs_to_x_y_a_b():
    cfg = load_config()
    letters = {a.name: a.letter for a in cfg.axes}
    assert letters == {"guidewire_insertion_mm": "X", "catheter_insertion_mm": "Y",
                       "guidewire_rotation_deg": "A", "catheter_rotation_deg": "B"}
    assert cfg.axis("guidewire_rotation_deg").rotary and cfg.axis("guidewire_rotation_deg").unit == "deg"


def _write(tmp_path, text):
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("old,new,message", [
    ('letter = "B"', 'letter = "X"', "share a controller letter"),
    ('letter = "B"', 'letter = "Q"', "letter = 'Q'"),
    ("max_rate_per_min = 600.0       # mm/min", "max_rate_per_min = -1", "must be > 0"),
    ("min = -1080.0", "min = 5000.0", "must be below max"),
    ("[axes.catheter_rotation_deg]", "[axes.catheter_twist_deg]", "unknown axis table"),
    ('feed_mode = "vector"', 'feed_mode = "fast"', "must be one of"),
    ("status_stale_s = 2.0", "status_stale_s = 0.1", "twice status_poll_s"),
    ("rotary = true", "rotary = false", "must have rotary = true"),
    ("baud = 115200", 'baud = "fast"', "expected an integer"),
    ("rate_fraction = 0.8", "rate_fraction = 1.5", "must be in (0, 1]"),
])
def test_config_errors_name_the_file_table_and_field(tmp_path, old, new, message):
    text = DEFAULT_PATH.read_text()
    assert old in text
    p = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(InputError, match=re.escape(message)) as err:
        load_config(p)
    assert str(p) in str(err.value)


def test_missing_config_and_bad_toml_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(InputError, match="robot config"):
        load_config(_write(tmp_path, "[link\nport="))
    with pytest.raises(InputError, match=r"missing table \[axes"):
        load_config(_write(tmp_path, DEFAULT_PATH.read_text().split("[axes.")[0]))
