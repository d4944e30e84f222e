"""Printer profiles: shipped ones resolve; a corpus of broken ones is refused in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fourdmesh.errors import ProfileError
from fourdmesh.profile import available_profiles, load_profile, profile_to_yaml

BAD = Path(__file__).parent / "bad_profiles"

# file -> words its one-line refusal must contain (the field and the problem)
EXPECTED = {
    "wrong_type.yaml": ["nozzle_diameter_mm", "valid number", "'wide'"],
    "unknown_key.yaml": ["process.layer_hieght_mm", "unknown field"],
    "negative_speed.yaml": ["process.print_feed_mm_min", "greater than 0", "-5000"],
    "hotend_above_limit.yaml": ["hotend_c 300", "hotend_max_c 275"],
    "bed_above_limit.yaml": ["bed_c 130", "bed_max_c 110"],
    "missing_field.yaml": ["build_volume", "required field is missing"],
    "bad_yaml.yaml": ["YAML syntax error", "line 3"],
    "not_mapping.yaml": ["YAML mapping"],
    "unknown_parent.yaml": ["inherits", "unknown profile 'no_such_printer'"],
    "loop_a.yaml": ["loop", "loop_a -> loop_b -> loop_a"],
    "template_unknown_key.yaml": ["gcode", "unknown key", "__import__"],
    "template_bad_brace.yaml": ["bad template", "{{ }}"],
    "margin_too_big.yaml": ["bed_margin_mm leaves no printable area"],
    "water_boiling.yaml": ["trigger.water_temp_c", "less than 100"],
    "bad_firmware.yaml": ["firmware", "'marlin' or 'reprap'"],
    "zero_baud.yaml": ["connection.baud", "greater than 0"],
    "binary.yaml": ["not a text file"],
    "empty.yaml": ["empty"],
    "negative_passive_end.yaml": ["process.passive_end_mm", "greater than or equal to 0", "-1"],
}


def test_corpus_is_complete():
    assert {p.name for p in BAD.glob("*.yaml")} - {"loop_b.yaml"} == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_broken_profile_refused_in_one_line(name):
    with pytest.raises(ProfileError) as info:
        load_profile(BAD / name)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(BAD / name)) or name == "unknown_parent.yaml"
    for word in EXPECTED[name]:
        assert word in message, (word, message)


def test_every_shipped_profile_resolves():
    names = set(available_profiles())
    assert {"stacker_s4", "generic_marlin"} <= names
    for name in names:
        profile = load_profile(name)
        assert profile.build_volume.x_mm > 0
        # Every template fills from the whitelist without error.
        for template in ("start", "end", "pause", "resume", "cancel"):
            profile.render(template)


def test_stacker_s4_is_the_papers_printer():
    p = load_profile("stacker_s4")
    assert (p.build_volume.x_mm, p.build_volume.y_mm, p.build_volume.z_mm) == (520, 320, 625)
    assert p.nozzle_diameter_mm == 0.8
    assert p.process.layer_height_mm == 0.2
    assert p.process.print_feed_mm_min == 5000
    assert p.material.name == "PLA"
    # Inherited from generic_marlin, overridden where the S4 differs.
    assert p.connection.baud == 250000
    assert p.connection.rx_buffer_bytes == 128
    assert p.temperatures.bed_max_c == 100
    assert round(p.trigger.water_temp_c * 9 / 5 + 32) == 175
    assert p.trigger.resolidify_temp_c == 60


def test_templates_fill_from_whitelist_only():
    p = load_profile("generic_marlin")
    lines = p.render("start")
    assert "M104 S210" in lines and "M190 S60" in lines
    assert p.render("pause", z_lift_mm=12.5)[2] == "G1 Z12.5 F600"
    with pytest.raises(KeyError):
        p.render("pause", os_system=1)


def test_user_profile_inherits_and_shadows(tmp_path, monkeypatch):
    monkeypatch.setenv("FOURDMESH_CONFIG_DIR", str(tmp_path))
    (tmp_path / "profiles").mkdir()
    (tmp_path / "profiles" / "my_s4.yaml").write_text(
        "name: My S4\ninherits: stacker_s4\ntemperatures: {hotend_c: 205}\n"
    )
    profile = load_profile("my_s4")
    assert profile.temperatures.hotend_c == 205
    assert profile.nozzle_diameter_mm == 0.8  # from stacker_s4
    assert available_profiles()["my_s4"].parent == tmp_path / "profiles"


def test_show_round_trips(tmp_path):
    text = profile_to_yaml(load_profile("stacker_s4"))
    path = tmp_path / "copy.yaml"
    path.write_text(text)
    original = load_profile("stacker_s4").model_dump(exclude={"inherits"})
    assert load_profile(path).model_dump(exclude={"inherits"}) == original


def test_cli_profiles_show_bad_file_exits_2():
    r = subprocess.run([sys.executable, "-m", "fourdmesh", "profiles", "show", str(BAD / "negative_speed.yaml")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr.count("\n") == 1 and "print_feed_mm_min" in r.stderr


def test_passive_ends_come_from_the_profile(tmp_path):
    from fourdmesh.pattern.actuate import passive_end_mm

    generic = load_profile("generic_marlin")  # unset: one line width
    assert generic.process.passive_end_mm is None
    assert passive_end_mm(generic) == generic.process.line_width_mm
    assert passive_end_mm(load_profile("stacker_s4")) == 0.0  # the actuator meets the joint
    path = tmp_path / "ends.yaml"
    path.write_text("name: Ends\ninherits: generic_marlin\nprocess:\n  passive_end_mm: 1.5\n")
    assert passive_end_mm(load_profile(path)) == 1.5


def test_the_material_gives_the_simulation_its_elasticity_and_strength(tmp_path):
    """A PETG-like material in a user profile reaches the load test; an impossible Poisson ratio is one line."""
    from fourdmesh.simulate.model import material_from_profile

    shipped = material_from_profile(load_profile("stacker_s4"))
    assert (shipped.e_mpa, shipped.nu, shipped.strength_mpa) == (3500.0, 0.36, 50.0)  # the paper's PLA
    path = tmp_path / "petg.yaml"
    path.write_text("inherits: stacker_s4\nname: S4 PETG\n"
                    "material: {name: PETG, youngs_modulus_mpa: 2100, poisson_ratio: 0.4, tensile_strength_mpa: 45}\n")
    mat = material_from_profile(load_profile(path))
    assert (mat.e_mpa, mat.nu, mat.strength_mpa) == (2100.0, 0.4, 45.0) and "PETG" in mat.source
    path.write_text("inherits: stacker_s4\nname: S4 odd\nmaterial: {poisson_ratio: 0.7}\n")
    with pytest.raises(ProfileError, match="poisson_ratio"):
        load_profile(path)
