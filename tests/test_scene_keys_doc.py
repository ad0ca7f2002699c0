"""docs/scene-keys.md is generated from the scene's declarations and must match them."""
import dataclasses

from tdem.scene import keys_doc, schema
from tdem.scene.declare import spec_of
from tdem.scene.keys import numeric_key_problem, scene_key


def test_committed_scene_keys_doc_is_up_to_date():
    committed = keys_doc.DOC_PATH.read_text(encoding="utf-8")
    assert committed == keys_doc.render(), "docs/scene-keys.md is out of date; run python -m tdem.scene.keys_doc"


def test_check_flag_reports_a_stale_file(tmp_path):
    stale = tmp_path / "scene-keys.md"
    stale.write_text("# old\n")
    assert keys_doc.main(["--check", "--out", str(stale)]) == 1
    assert keys_doc.main(["--out", str(stale)]) == 0
    assert keys_doc.main(["--check", "--out", str(stale)]) == 0


def test_every_declared_key_has_a_doc_line():
    for cls in (schema.SimulationConfig, schema.Material, schema.Interaction, schema.ParticleBody, schema.PithMode,
                schema.StalkBody, schema.BondConfig, schema.Wall, schema.OutputConfig, schema.Scene):
        for f in dataclasses.fields(cls):
            spec = spec_of(f)
            assert spec is None or (spec.doc and "\n" not in spec.doc), f"{cls.__name__}.{f.name}"


def test_dotted_scene_keys_resolve_through_the_declaration():
    assert scene_key("bond.disk_radius").field == "disk_radius_m"
    assert scene_key("interactions.3.restitution").field == "restitution"
    assert scene_key("bodies.0.pith.small.sd").field == "sd_radius_m"
    assert scene_key("materials.anything.density").field == "density_kg_m3"
    assert scene_key("bond.disk_radiuss") is None
    assert scene_key("interactions.x.restitution") is None
    assert numeric_key_problem("bond.disk_radius") is None
    assert "not a scene key" in numeric_key_problem("bond.nope")
    assert "does not take a number" in numeric_key_problem("simulation.backend")
