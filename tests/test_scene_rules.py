"""Cross-field rules live on the class that owns the fields; the loader and the builder both ask it."""
import dataclasses

import pytest

from tdem.scene.schema import BondConfig, PithMode, StalkBody
from test_scene_load import STALK_SCENE, edited, error_of


def _stalk(**kw):
    base = dict(kind="stalk", material="stalk", diameter_m=15e-3, length_m=5.4e-3, cortex_thickness_m=1.8e-3,
                small=PithMode(0.45e-3, 0.05e-3, 0.9), large=PithMode(0.65e-3, 0.05e-3, 0.1))
    base.update(kw)
    return StalkBody(**base)


@pytest.mark.parametrize("change, key, words", [
    (dict(cortex_spheres_per_ring=2), "cortex_spheres_per_ring", ">= 3"),
    (dict(axis="w"), "axis", '"x", "y", "z"'),
    (dict(cortex_thickness_m=8e-3), "cortex_thickness", "leaves no pith"),
    (dict(small=PithMode(0.45e-3, 0.2e-3, 0.9)), "pith.small.sd", "mean +- 3 sd"),
    (dict(small=PithMode(0.45e-3, 0.05e-3, 0.9, count=10)), "pith.large.count", "both pith modes"),
    (dict(release_to_rest=True), "pith.release_to_rest", "compressed"),
    (dict(into_cortex=True), "pith.into_cortex", "compressed"),
    (dict(packing="compressed", release_to_rest=True, axes_m=(15e-3, 12e-3)), "pith.release_to_rest",
     "round section"),
])
def test_stalk_problem_names_the_key_and_the_fix(change, key, words):
    found = _stalk(**change).problem()
    assert found is not None and found[0] == key and words in found[1]
    assert _stalk().problem() is None


def test_a_compressed_pith_may_have_an_elliptical_section():
    # the loop's elliptical_section candidate needs it on the shipped (compressed) scenes
    assert _stalk(packing="compressed", axes_m=(15e-3, 12e-3)).problem() is None


def test_loader_now_refuses_what_only_the_builder_refused(tmp_path):
    # issue 16: one rule on StalkBody, so a scene that cannot be built fails when it loads
    message = error_of(tmp_path, edited(STALK_SCENE, ("fraction_by", "release_to_rest = true\nfraction_by")))
    assert message.startswith("bodies.0.pith.release_to_rest in ") and "compressed" in message


@pytest.mark.parametrize("change, key, words", [
    (dict(disk_radius_m=None), "", "exactly one of disk_radius"),
    (dict(disk_radius_scale=0.8), "", "exactly one of disk_radius"),
    (dict(target_bonds_per_particle=4.6, contact_radius_factor=1.2), "", "not both"),
    (dict(separation_factor=1.2), "separation_factor", "break_on_separation"),
])
def test_bond_problem(change, key, words):
    bond = BondConfig(1e9, 1e9, 1e6, 1e6, disk_radius_m=0.5e-3)
    assert bond.problem() is None
    found = dataclasses.replace(bond, **change).problem()
    assert found is not None and found[0] == key and words in found[1]


def test_bond_problem_from_the_file_knows_what_was_given(tmp_path):
    message = error_of(tmp_path, edited(STALK_SCENE, ('disk_radius = "0.78 mm"', 'disk_radius = "0.78 mm"\n'
                                                      'contact_radius_factor = 1.1\ntarget_bonds_per_particle = 4.6')))
    assert message.startswith("bond in ") and "not both" in message
