"""calibration/twin.toml loads into validated TwinParams; bad files say where and what."""

from pathlib import Path

import pytest

from navigator.errors import InputError
from navigator.twin.params import DEFAULT_PATH, load_twin_params


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_PATH.read_text()
    assert old in text
    p = tmp_path / "twin.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_perfect_set_has_no_losses():
    lo = load_twin_params("perfect").losses
    assert lo.wall_friction == 0 and lo.insertion_slip == 0
    assert lo.insertion_stick_mm == 0 and lo.insertion_kinetic_mm == 0
    assert lo.rotation_backlash_deg == 0 and lo.rotation_windup_deg == 0
    assert lo.rotation_gain == 1 and lo.rotation_whip_deg == 0


def test_realistic_set_has_every_loss_and_paper_tools():
    p = load_twin_params("realistic")
    lo = p.losses
    assert lo.wall_friction > 0 and lo.insertion_slip > 0 and lo.rotation_backlash_deg > 0
    assert lo.rotation_windup_deg > lo.rotation_windup_kinetic_deg > 0
    assert p.guidewire.diameter_mm == pytest.approx(0.89)  # 0.035 inch
    assert p.guidewire.tip_bend_radius_mm == 5.0 and 45 <= p.guidewire.tip_bend_angle_deg <= 90
    assert p.catheter.tip_bend_angle_deg == 30.0


def test_out_of_range_value_names_file_line_and_field(tmp_path):
    p = _edited(tmp_path, "insertion_slip = 0.04", "insertion_slip = 1.5")
    with pytest.raises(InputError) as e:
        load_twin_params("realistic", p)
    msg = str(e.value)
    line = next(i for i, s in enumerate(p.read_text().splitlines(), 1) if "insertion_slip = 1.5" in s)
    assert f"{p}:{line}" in msg and "insertion_slip" in msg and "[0.0, 0.9]" in msg


def test_non_number_and_missing_field_are_reported(tmp_path):
    p = _edited(tmp_path, "segment_mm = 2.0", 'segment_mm = "two"')
    with pytest.raises(InputError, match="segment_mm.*finite number"):
        load_twin_params("perfect", p)
    p = _edited(tmp_path, "rotation_gain = 0.97\n", "")
    with pytest.raises(InputError, match="lacks field 'rotation_gain'"):
        load_twin_params("realistic", p)


def test_kinetic_above_static_friction_is_rejected(tmp_path):
    p = _edited(tmp_path, "rotation_windup_kinetic_deg = 4.0", "rotation_windup_kinetic_deg = 20.0")
    with pytest.raises(InputError, match="rotation_windup_kinetic_deg must not exceed"):
        load_twin_params("realistic", p)


def test_unknown_set_and_unreadable_file_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="present: \\['perfect', 'realistic'\\]"):
        load_twin_params("ideal")
    with pytest.raises(InputError, match="cannot read"):
        load_twin_params("perfect", tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[tools\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_twin_params("perfect", bad)
