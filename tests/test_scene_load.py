"""Scene loading: conversion to SI, validation messages, overrides, files, hashing."""
import dataclasses
import json
import shutil
import tomllib
from pathlib import Path

import pytest

from tdem.errors import SceneError
from tdem.scene import apply_overrides, load_scene, scene_digest, scene_hash
from tdem.scene.schema import ParticleBody, PithMode, StalkBody

DATA = Path(__file__).parent / "data"

EXAMPLE = """\
[simulation]
backend = "cpu"
precision = "f64"
dt = 1e-7
dt_fraction = 0.2
duration = 0.01
gravity = [0.0, 0.0, 0.0]
seed = 1
output_interval = 1e-5
[materials.glass]
density = 2800
poisson = 0.2
shear_modulus = 2.0e10
[materials.steel]
density = 7850
poisson = 0.3
shear_modulus = 7.94e10
[[interactions]]
materials = ["glass", "glass"]
restitution = 0.5
static_friction = 0.3
rolling_friction = 0.0
[[interactions]]
materials = ["glass", "steel"]
restitution = 0.5
static_friction = 0.3
[[bodies]]
kind = "particles"
material = "glass"
positions = [[0.0, 0.0, 0.0105]]
radii = [0.01]
velocities = [[0.0, 0.0, -0.2]]
[[walls]]
name = "floor"
kind = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
material = "steel"
velocity = [0.0, 0.0, 0.0]
size = [0.05, 0.05]
"""

# The paper's stalk (15 mm diameter, 1.8 mm cortex, 19.8 mm long, pith radii 0.4/0.6 mm)
# between a fixed floor and a loading platen.
STALK_SCENE = """\
[simulation]
gravity = [0, 0, "-9.81 m/s^2"]
[materials.stalk]
density = "1028 kg/m^3"
poisson = 0.3
shear_modulus = "4.56 MPa"
[materials.steel]
density = 7850
poisson = 0.3
shear_modulus = 7.94e10
[[interactions]]
materials = ["stalk", "stalk"]
restitution = 0.5
static_friction = 0.47
[[interactions]]
materials = ["stalk", "steel"]
restitution = 0.5
static_friction = 0.3
[bond]
normal_stiffness_per_area = "4.61e7 N/m^3"
shear_stiffness_per_area = "5.21e7 N/m^3"
critical_normal_stress = "1 MPa"
critical_shear_stress = "1 MPa"
disk_radius = "0.78 mm"
[[bodies]]
kind = "stalk"
material = "stalk"
diameter = "15 mm"
length = "19.8 mm"
cortex_thickness = "1.8 mm"
ring_spacing = "1.8 mm"
axis = "y"
center = [0, 0, "7.5 mm"]
[bodies.pith]
fraction_by = "number"
target_solid_fraction = 0.55
small = { mean_radius = "0.4 mm", sd = "0.05 mm", fraction = 0.9 }
large = { mean_radius = "0.6 mm", sd = "0.05 mm", fraction = 0.1 }
[[walls]]
name = "floor"
kind = "plane"
point = [0, 0, 0]
normal = [0, 0, 2]
material = "steel"
[[walls]]
name = "platen"
kind = "plane"
point = [0, 0, "15.5 mm"]
normal = [0, 0, -1]
material = "steel"
velocity = [0, 0, "-10 mm/min"]
role = "loading"
stop_displacement = "4 mm"
"""


def write(tmp_path, text, name="x.toml"):
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def edited(text, *replacements, extra=""):
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new, 1)
    return text + extra


def error_of(tmp_path, text, overrides=None, name="x.toml"):
    path = write(tmp_path, text, name)
    with pytest.raises(SceneError) as info:
        load_scene(path, overrides)
    message = str(info.value)
    assert "\n" not in message
    assert name in message
    return message


# ---------------------------------------------------------------- example scene


def test_example_scene_loads_with_si_values(tmp_path):
    scene = load_scene(write(tmp_path, EXAMPLE))
    assert scene.simulation.dt_s == 1e-7
    assert scene.simulation.duration_s == 0.01
    assert scene.simulation.max_neighbours == 24  # schema default kept
    assert [m.name for m in scene.materials] == ["glass", "steel"]
    glass = scene.materials[scene.material_index("glass")]
    assert glass.density_kg_m3 == 2800.0
    # E = 2 G (1 + nu)
    assert glass.youngs_modulus_Pa == pytest.approx(2 * 2.0e10 * 1.2)
    assert scene.interaction_for("steel", "glass").static_friction == 0.3
    assert scene.interaction_for("steel", "glass").rolling_friction == 0.0
    (body,) = scene.bodies
    assert isinstance(body, ParticleBody)
    assert body.positions_m == ((0.0, 0.0, 0.0105),)
    assert body.radii_m == (0.01,)
    assert body.velocities_m_per_s == ((0.0, 0.0, -0.2),)
    assert body.bonds is None and body.source_file is None
    assert scene.walls[0].normal == (0.0, 0.0, 1.0)
    assert scene.bond is None
    assert scene.source_path == str(tmp_path / "x.toml")
    assert scene.document["bodies"][0]["radii"] == [0.01]


def _to_toml(document) -> str:
    """A minimal TOML writer for scene documents (tables, arrays of tables, scalars, lists)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(v)

    lines = []
    for section, content in document.items():
        if isinstance(content, list):
            for item in content:
                lines.append(f"[[{section}]]")
                lines += [f"{k} = {value(v)}" for k, v in item.items()]
        elif section == "materials":
            for name, table in content.items():
                lines.append(f"[materials.{name}]")
                lines += [f"{k} = {value(v)}" for k, v in table.items()]
        else:
            lines.append(f"[{section}]")
            lines += [f"{k} = {value(v)}" for k, v in content.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("text", [EXAMPLE, STALK_SCENE])
def test_round_trip_through_the_resolved_document(tmp_path, text):
    first = load_scene(write(tmp_path, text, "a.toml"))
    second = load_scene(write(tmp_path, _to_toml(first.document), "b.toml"))
    strip = dict(source_path=None, document=None)
    assert dataclasses.replace(first, **strip) == dataclasses.replace(second, **strip)
    assert scene_hash(first) == scene_hash(second)


# ---------------------------------------------------------------- units in scenes


def test_quantities_with_units_are_converted(tmp_path):
    text = edited(
        EXAMPLE,
        ("dt = 1e-7", 'dt = "0.1 us"'),
        ("density = 2800", 'density = "2.8 g/cm^3"'),
        ("radii = [0.01]", 'radii = ["10 mm"]'),
        ("velocities = [[0.0, 0.0, -0.2]]", 'velocities = ["[0, 0, -200] mm/s"]'),
        ("size = [0.05, 0.05]", 'size = "[50, 50] mm"'),
    )
    scene = load_scene(write(tmp_path, text))
    assert scene.simulation.dt_s == pytest.approx(1e-7)
    assert scene.materials[0].density_kg_m3 == pytest.approx(2800.0)
    assert scene.bodies[0].radii_m == pytest.approx((0.01,))
    assert scene.bodies[0].velocities_m_per_s[0] == pytest.approx((0.0, 0.0, -0.2))
    assert scene.walls[0].size_m == pytest.approx((0.05, 0.05))


def test_stalk_scene_loads(tmp_path):
    scene = load_scene(write(tmp_path, STALK_SCENE))
    (stalk,) = scene.bodies
    assert isinstance(stalk, StalkBody)
    assert stalk.diameter_m == pytest.approx(0.015)
    assert stalk.length_m == pytest.approx(0.0198)
    assert stalk.axis == "y"
    assert stalk.center_m == pytest.approx((0.0, 0.0, 0.0075))
    assert stalk.small == PithMode(pytest.approx(0.4e-3), pytest.approx(0.05e-3), 0.9)
    assert stalk.large.mean_radius_m == pytest.approx(0.6e-3)
    assert stalk.target_solid_fraction == 0.55
    assert stalk.cortex_spheres_per_ring == 24  # default
    assert scene.bond.disk_radius_m == pytest.approx(0.78e-3)
    assert scene.bond.normal_stiffness_per_area_N_per_m3 == pytest.approx(4.61e7)
    assert scene.simulation.gravity_m_per_s2 == pytest.approx((0.0, 0.0, -9.81))
    assert scene.simulation.duration_s is None  # the loading wall ends the run
    floor, platen = scene.walls
    assert floor.normal == pytest.approx((0.0, 0.0, 1.0))  # normalised from [0, 0, 2]
    assert platen.velocity_m_per_s == pytest.approx((0.0, 0.0, -0.01 / 60))
    assert scene.loading_wall is platen
    assert platen.stop_displacement_m == pytest.approx(0.004)


def test_partial_pith_mode_keeps_schema_defaults(tmp_path):
    text = edited(STALK_SCENE, ('large = { mean_radius = "0.6 mm", sd = "0.05 mm", fraction = 0.1 }',
                                'large = { mean_radius = "0.6 mm" }'))
    stalk = load_scene(write(tmp_path, text)).bodies[0]
    assert stalk.large.sd_radius_m == StalkBody.large.sd_radius_m
    assert stalk.large.fraction == StalkBody.large.fraction


# ---------------------------------------------------------------- files


def _copy_data(tmp_path, *names):
    (tmp_path / "data").mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(DATA / name, tmp_path / "data" / name)


PARTICLE_FILE_SCENE = edited(
    EXAMPLE,
    ('positions = [[0.0, 0.0, 0.0105]]\nradii = [0.01]\nvelocities = [[0.0, 0.0, -0.2]]\n',
     'file = "../data/packing.csv"\nbonds = "../data/bonds.csv"\n'),
    extra="""
[bond]
normal_stiffness_per_area = 4.61e7
shear_stiffness_per_area = 5.21e7
critical_normal_stress = 1e6
critical_shear_stress = 1e6
disk_radius_scale = 0.8
""",
)


def test_particle_file_with_velocities_and_bonds_relative_to_scene(tmp_path, monkeypatch):
    _copy_data(tmp_path, "packing.csv", "bonds.csv")
    write(tmp_path, PARTICLE_FILE_SCENE, "scenes/x.toml")
    # relative paths in the scene are taken from the scene's folder, not the working folder
    monkeypatch.chdir(tmp_path / "data")
    scene = load_scene("../scenes/x.toml")
    (body,) = scene.bodies
    assert len(body.radii_m) == 4
    assert body.positions_m[1] == (0.002, 0.0, 0.002)
    assert body.radii_m[3] == 0.0015
    assert body.velocities_m_per_s[2] == (0.1, 0.0, 0.0)
    assert body.angular_velocities_rad_per_s[1] == (0.0, 0.0, 5.0)
    assert body.bonds == ((0, 1), (1, 3), (0, 2))
    assert body.materials is None
    assert Path(body.source_file).resolve() == (tmp_path / "data" / "packing.csv").resolve()


def test_particle_file_units_row_and_material_column(tmp_path):
    _copy_data(tmp_path, "packing_units.csv")
    text = edited(
        EXAMPLE,
        ('positions = [[0.0, 0.0, 0.0105]]\nradii = [0.01]\nvelocities = [[0.0, 0.0, -0.2]]\n',
         'file = "data/packing_units.csv"\n'),
        ('material = "glass"\nfile', 'file'),
        extra="""
[materials.rubber]
density = 1100
poisson = 0.45
shear_modulus = 1e6
[[interactions]]
materials = ["rubber", "rubber"]
restitution = 0.8
static_friction = 0.9
[[interactions]]
materials = ["rubber", "glass"]
restitution = 0.6
static_friction = 0.5
[[interactions]]
materials = ["steel", "rubber"]
restitution = 0.7
static_friction = 0.6
""",
    )
    body = load_scene(write(tmp_path, text)).bodies[0]
    assert body.positions_m[1] == pytest.approx((3e-3, 0.0, 2e-3))
    assert body.radii_m == pytest.approx((1e-3, 0.5e-3))
    assert body.velocities_m_per_s[0] == pytest.approx((0.0, 0.0, -0.6 / 60))
    assert body.materials == ("glass", "rubber")
    assert body.material == "glass"
    assert body.angular_velocities_rad_per_s is None


def test_inline_bonds(tmp_path):
    text = edited(PARTICLE_FILE_SCENE, ('bonds = "../data/bonds.csv"', "bonds = [[0, 3], [2, 1]]"))
    _copy_data(tmp_path, "packing.csv")
    scene = load_scene(write(tmp_path, text, "scenes/x.toml"))
    assert scene.bodies[0].bonds == ((0, 3), (2, 1))


@pytest.mark.parametrize(
    "bonds, fragment",
    [
        ("i,j\n0,1\n1,4\n", "particle 4 does not exist; rows are numbered 0..3"),
        ("i,j\n0,1\n2,2\n", "joins a particle to itself"),
        ("i,j\n0,1\n1,0\n", "listed twice"),
        ("a,b\n0,1\n", "expected i,j"),
        ("i,j\n0,x\n", "not whole numbers"),
    ],
)
def test_bad_bonds_file(tmp_path, bonds, fragment):
    _copy_data(tmp_path, "packing.csv")
    (tmp_path / "data" / "bonds.csv").write_text(bonds)
    message = error_of(tmp_path, PARTICLE_FILE_SCENE, name="scenes/x.toml")
    assert "bodies.0.bonds" in message and fragment in message


@pytest.mark.parametrize(
    "packing, fragment",
    [
        ("x,y,z,radius\n0,0,0.002,0.001\n0,0,0.005,-0.001\n", "line 3: radius '-0.001' is out of range"),
        ("x,y,z,radius\n0,0,0.002,oops\n", "line 2: radius 'oops' is not a number"),
        ("x,y,z\n0,0,0.002\n", "no 'radius' column"),
        ("x,y,z,radus\n0,0,0.002,0.001\n", "did you mean 'radius'?"),
        ("x,y,z,radius,vx\n0,0,0.002,0.001,0\n", "not all of ['vx', 'vy', 'vz']"),
        ("x,y,z,radius\n0,0,0.002\n", "line 2: 3 cells"),
        ("x,y,z,radius\n", "no particle rows"),
        ("x,y,z,radius\ns,mm,mm,mm\n0,0,2,1\n", "unit of 'x': '1 s' has units of time"),
    ],
)
def test_bad_particle_file(tmp_path, packing, fragment):
    _copy_data(tmp_path, "bonds.csv")
    (tmp_path / "data" / "packing.csv").write_text(packing)
    text = edited(PARTICLE_FILE_SCENE, ('bonds = "../data/bonds.csv"\n', ""))
    message = error_of(tmp_path, text, name="scenes/x.toml")
    assert "bodies.0.file" in message and fragment in message


def test_missing_particle_file(tmp_path):
    message = error_of(tmp_path, PARTICLE_FILE_SCENE, name="scenes/x.toml")
    assert "bodies.0.file" in message and "cannot read" in message and "packing.csv" in message


def test_bonds_need_a_bond_table(tmp_path):
    _copy_data(tmp_path, "packing.csv", "bonds.csv")
    text = PARTICLE_FILE_SCENE[: PARTICLE_FILE_SCENE.index("[bond]")]
    message = error_of(tmp_path, text, name="scenes/x.toml")
    assert "bodies.0.bonds" in message and "[bond]" in message


def test_file_and_inline_particles_together_is_an_error(tmp_path):
    _copy_data(tmp_path, "packing.csv")
    text = edited(EXAMPLE, ("radii = [0.01]", 'radii = [0.01]\nfile = "data/packing.csv"'))
    message = error_of(tmp_path, text)
    assert "bodies.0.file" in message and "not both" in message


# ---------------------------------------------------------------- error messages


def test_unknown_top_level_key_suggests_closest(tmp_path, monkeypatch):
    write(tmp_path, EXAMPLE.replace("[simulation]", "[simulaton]"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SceneError) as info:
        load_scene("x.toml")
    assert str(info.value) == "unknown key 'simulaton' in x.toml; did you mean 'simulation'?"


@pytest.mark.parametrize(
    "old, new, fragment",
    [
        ("density = 2800", "densty = 2800", "unknown key 'materials.glass.densty' in"),
        ("velocities =", "velocitys =", "did you mean 'bodies.0.velocities'?"),
        ("size = [0.05, 0.05]", "sise = [0.05, 0.05]", "did you mean 'walls.0.size'?"),
        ("radii = [0.01]", 'radii = [0.01]\ndiameter = "1 mm"', 'only for kind = "stalk"'),
        ("seed = 1", "zzzz = 1", "allowed keys here: backend, precision"),
    ],
)
def test_unknown_nested_keys(tmp_path, old, new, fragment):
    message = error_of(tmp_path, edited(EXAMPLE, (old, new)))
    assert fragment in message


@pytest.mark.parametrize(
    "old, new, key, fragment",
    [
        # wrong types
        ("seed = 1", "seed = 1.5", "simulation.seed", "not a whole number"),
        ('backend = "cpu"', 'backend = "gpu"', "simulation.backend", 'use one of "cpu", "cuda", "vulkan", "auto"'),
        ('precision = "f64"', 'precision = "f46"', "simulation.precision", 'did you mean "f64"?'),
        ("density = 2800", "density = true", "materials.glass.density", "is a boolean"),
        ('materials = ["glass", "glass"]', 'materials = "glass"', "interactions.0.materials", "pair of names"),
        ("gravity = [0.0, 0.0, 0.0]", "gravity = [0.0, 0.0]", "simulation.gravity", "has 2 values"),
        ('kind = "plane"', 'kind = "sphere"', "walls.0.kind", 'use one of "plane"'),
        ('kind = "particles"', 'kind = "blob"', "bodies.0.kind", 'use one of "particles", "stalk"'),
        # wrong units
        ("dt = 1e-7", 'dt = "2 mm"', "simulation.dt",
         "'2 mm' has units of length, expected time (s), e.g. '2e-7 s'"),
        ("shear_modulus = 2.0e10", 'shear_modulus = "2e10 N"', "materials.glass.shear_modulus",
         "has units of force, expected pressure (Pa)"),
        ("radii = [0.01]", 'radii = ["10 mmm"]', "bodies.0.radii[0]", "cannot be read as a quantity"),
        # out of range
        ("radii = [0.01]", "radii = [0.0]", "bodies.0.radii[0]", "allowed: radii > 0"),
        ("radii = [0.01]", "radii = [-0.01]", "bodies.0.radii[0]", "out of range"),
        ("poisson = 0.2", "poisson = 0.5", "materials.glass.poisson", "allowed: 0 <= poisson < 0.5"),
        ("poisson = 0.2", "poisson = -0.1", "materials.glass.poisson", "out of range"),
        ("restitution = 0.5", "restitution = 0.0", "interactions.0.restitution", "0 < restitution <= 1"),
        ("restitution = 0.5", "restitution = 1.01", "interactions.0.restitution", "0 < restitution <= 1"),
        ("static_friction = 0.3", "static_friction = -0.3", "interactions.0.static_friction", ">= 0"),
        ("dt_fraction = 0.2", "dt_fraction = 1.5", "simulation.dt_fraction", "0 < dt_fraction <= 1"),
        ("dt = 1e-7", 'dt = "-1 s"', "simulation.dt", "'-1 s' (= -1 s) is out of range"),
        ("size = [0.05, 0.05]", "size = [0.05, 0.0]", "walls.0.size[1]", "size > 0"),
        ("seed = 1", "seed = 1\nthreads = 0", "simulation.threads", "threads >= 1"),
        ("seed = 1", "seed = 1\ndensity_scale = 0.5", "simulation.density_scale", "density_scale >= 1"),
        # geometry and cross checks
        ("positions = [[0.0, 0.0, 0.0105]]", "positions = [[0.0, 0.0, 0.005]]", "bodies.0.positions[0]",
         "overlaps wall 'floor'"),
        ("positions = [[0.0, 0.0, 0.0105]]", "positions = [[0.0, 0.0, -0.5]]", "bodies.0.positions[0]",
         "overlaps wall 'floor'"),
        ("normal = [0.0, 0.0, 1.0]", "normal = [0.0, 0.0, 0.0]", "walls.0.normal", "zero vector"),
        ("radii = [0.01]", "radii = [0.01, 0.02]", "bodies.0.radii", "has 2 values but positions has 1"),
        ('material = "steel"', 'material = "steal"', "walls.0.material",
         "material 'steal' is not defined in [materials]"),
        ('materials = ["glass", "steel"]', 'materials = ["glass", "iron"]', "interactions.1.materials",
         "'iron' is not defined"),
        ('materials = ["glass", "steel"]', 'materials = ["glass", "glass"]', "interactions.1.materials",
         "repeats interactions.0"),
        ("duration = 0.01\n", "", "simulation.duration", "nothing else ends the run"),
    ],
)
def test_invalid_values_name_file_and_key(tmp_path, old, new, key, fragment):
    message = error_of(tmp_path, edited(EXAMPLE, (old, new)))
    assert key in message
    assert fragment in message


def test_missing_required_key(tmp_path):
    message = error_of(tmp_path, edited(EXAMPLE, ("poisson = 0.2\n", "")))
    assert message.startswith("missing required key 'materials.glass.poisson' in ")
    assert "0 <= poisson < 0.5" in message


@pytest.mark.parametrize(
    "old, new, fragment",
    [
        ("radii = [0.01]\n", "", "missing required key 'bodies.0.radii'"),
        ('kind = "particles"\n', "", "missing required key 'bodies.0.kind'"),
        ('name = "floor"\n', "", "missing required key 'walls.0.name'"),
        ('restitution = 0.5\nstatic_friction = 0.3\n[[bodies]]', 'static_friction = 0.3\n[[bodies]]',
         "missing required key 'interactions.1.restitution'"),
        ('material = "glass"\npositions', "positions", "missing required key 'bodies.0.material'"),
    ],
)
def test_missing_required_keys_elsewhere(tmp_path, old, new, fragment):
    assert fragment in error_of(tmp_path, edited(EXAMPLE, (old, new)))


def test_missing_materials_and_bodies_tables(tmp_path):
    no_bodies = EXAMPLE[: EXAMPLE.index("[[bodies]]")] + EXAMPLE[EXAMPLE.index("[[walls]]"):]
    assert "missing required table [[bodies]]" in error_of(tmp_path, no_bodies)
    no_materials = EXAMPLE[: EXAMPLE.index("[materials.glass]")] + EXAMPLE[EXAMPLE.index("[[interactions]]"):]
    assert "missing required table [materials]" in error_of(tmp_path, no_materials)


def test_section_of_wrong_type(tmp_path):
    rest = EXAMPLE[EXAMPLE.index("[materials.glass]"):]
    message = error_of(tmp_path, "simulation = 3\n" + rest)
    assert "simulation in " in message and "expected a table [simulation], got 3" in message
    message = error_of(tmp_path, "interactions = 3\n" + EXAMPLE.replace("[[interactions]]", "[[interaction]]"))
    assert "interactions in " in message and "expected an array of tables [[interactions]]" in message


def test_particle_in_file_overlapping_wall_names_line(tmp_path):
    _copy_data(tmp_path, "bonds.csv")
    (tmp_path / "data" / "packing.csv").write_text("# comment\nx,y,z,radius\n0,0,0.002,0.001\n0,0,0.0005,0.001\n")
    text = edited(PARTICLE_FILE_SCENE, ('bonds = "../data/bonds.csv"\n', ""))
    message = error_of(tmp_path, text, name="scenes/x.toml")
    assert "bodies.0.file" in message and "packing.csv line 4" in message and "overlaps wall 'floor'" in message


def _resting_scene(tmp_path, rows):
    (tmp_path / "data").mkdir(parents=True, exist_ok=True)
    (tmp_path / "data" / "packing.csv").write_text("x,y,z,radius\n" + rows)
    return edited(PARTICLE_FILE_SCENE, ('bonds = "../data/bonds.csv"\n', ""))


def test_a_settled_packing_resting_on_its_wall_loads_and_reports_its_overlaps(tmp_path):
    # settled in another code: 1 mm spheres sit 1 um into the floor (0.1 % of the radius)
    # and 2 um into each other (0.2 %), as Hertz contacts at rest under gravity do
    text = _resting_scene(tmp_path, "0,0,0.000999,0.001\n0,0,0.002997,0.001\n")
    scene = load_scene(write(tmp_path, text, "scenes/x.toml"))
    from tdem.prepare import initial_contact_state
    from tdem.specimen import assemble

    state = initial_contact_state(scene, assemble(scene))
    assert state["max_initial_wall_overlap_m"] == pytest.approx(1e-6, rel=1e-6)
    assert state["max_initial_wall_overlap_ratio"] == pytest.approx(1e-3, rel=1e-6)
    assert state["max_initial_overlap_m"] == pytest.approx(2e-6, rel=1e-6)
    assert state["n_overlapping_pairs"] == 1


def test_interpenetration_beyond_a_resting_contact_is_refused(tmp_path):
    # 20 um into the floor: 2 % of the radius, twice what a resting contact may have
    message = error_of(tmp_path, _resting_scene(tmp_path, "0,0,0.00098,0.001\n"), name="scenes/x.toml")
    assert "packing.csv line 2" in message and "overlaps wall 'floor' by 2e-05 m" in message
    assert "more than 1% of its radius" in message
    # two spheres 0.1 mm into each other: 10 % of the smaller radius
    message = error_of(tmp_path, _resting_scene(tmp_path, "0,0,0.002,0.001\n0,0,0.0039,0.001\n"),
                       name="scenes/x.toml")
    assert "packing.csv lines 2 and 3" in message and "particles 0 and 1 overlap by 0.0001 m" in message
    assert "10.0% of the smaller radius" in message


def test_missing_interaction_pair(tmp_path):
    text = EXAMPLE.replace('[[interactions]]\nmaterials = ["glass", "steel"]\nrestitution = 0.5\n'
                           'static_friction = 0.3\n', "")
    message = error_of(tmp_path, text)
    assert message.startswith("interactions in ")
    assert "'glass' and 'steel'" in message and "wall 'floor'" in message


def test_stalk_region_materials_need_interactions(tmp_path):
    text = edited(STALK_SCENE, ('material = "stalk"\ndiameter', 'material = "stalk"\npith_material = "pith"\n'
                                                                   'diameter'),
                  extra='[materials.pith]\ndensity = 900\npoisson = 0.3\nshear_modulus = 1e6\n')
    message = error_of(tmp_path, text)
    assert "'stalk' and 'pith'" in message
    extra = "".join(
        f'[[interactions]]\nmaterials = ["{a}", "{b}"]\nrestitution = 0.5\nstatic_friction = 0.4\n'
        for a, b in (("stalk", "pith"), ("pith", "pith"))
    )
    message = error_of(tmp_path, text + extra)
    assert "'pith' and 'steel'" in message
    extra += '[[interactions]]\nmaterials = ["steel", "pith"]\nrestitution = 0.5\nstatic_friction = 0.4\n'
    scene = load_scene(write(tmp_path, text + extra))
    assert scene.bodies[0].pith_material == "pith"


def test_malformed_toml_reports_line(tmp_path):
    text = EXAMPLE.replace("seed = 1", "seed = = 1")
    message = error_of(tmp_path, text)
    assert "malformed TOML" in message
    assert "line 8" in message


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match=r"nope\.toml: cannot read scene file"):
        load_scene(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "old, new, key, fragment",
    [
        ('cortex_thickness = "1.8 mm"', 'cortex_thickness = "7.5 mm"', "bodies.0.cortex_thickness",
         "leaves no pith"),
        ('ring_spacing = "1.8 mm"', 'ring_spacing = "0 mm"', "bodies.0.ring_spacing", "ring_spacing > 0"),
        ('ring_spacing = "1.8 mm"', 'ring_spacing = "50 mm"', "bodies.0.ring_spacing", "no room for a cortex ring"),
        ('mean_radius = "0.4 mm", sd = "0.05 mm"', 'mean_radius = "0.4 mm", sd = "0.2 mm"', "bodies.0.pith.small.sd",
         "must stay positive"),
        ('axis = "y"', 'axis = "y"\naxes = ["15 mm", "3 mm"]', "bodies.0.cortex_thickness", "leaves no pith"),
        ('axis = "y"', 'axis = "y"\naxes = ["15 mm", "8.5 mm"]', "bodies.0.axes", "too flat"),
        ('axis = "y"', 'axis = "y"\noverlap_tolerance = 0', "bodies.0.overlap_tolerance", "0 < overlap_tolerance < 1"),
        ('cortex_thickness = "1.8 mm"', 'cortex_thickness = "1.8 mm"\ncortex_radius = "8 mm"',
         "bodies.0.cortex_radius", "must be less than half the diameter"),
        ('mean_radius = "0.6 mm", sd = "0.05 mm"', 'mean_radius = "5.6 mm", sd = "0.05 mm"',
         "bodies.0.pith.large.mean_radius", "do not fit in the pith"),
        ("fraction = 0.1", "fraction = 0.2", "bodies.0.pith", "must sum to 1"),
        ("target_solid_fraction = 0.55", "target_solid_fraction = 0.8", "bodies.0.pith.target_solid_fraction",
         "0 < target_solid_fraction < 0.74"),
        ('fraction_by = "number"', 'fraction_by = "mass"', "bodies.0.pith.fraction_by", '"number", "volume"'),
        ("ring_spacing", "cortex_spheres_per_ring = 2\nring_spacing", "bodies.0.cortex_spheres_per_ring", ">= 3"),
        ('axis = "y"', 'axis = "w"', "bodies.0.axis", 'use one of "x", "y", "z"'),
        ('small = {', 'smal = {', "bodies.0.pith.smal", "did you mean 'bodies.0.pith.small'?"),
        ('diameter = "15 mm"\n', "", "bodies.0.diameter", "missing required key"),
        ('center = [0, 0, "7.5 mm"]', 'center = [0, 0, "7 mm"]', "bodies.0", "crosses wall 'floor'"),
        ('point = [0, 0, "15.5 mm"]', 'point = [0, 0, "14 mm"]', "bodies.0", "crosses wall 'platen'"),
        ('stop_displacement = "4 mm"\n', "", "walls.1.stop_displacement", "a loading wall needs it"),
        ('velocity = [0, 0, "-10 mm/min"]', "velocity = [0, 0, 0]", "walls.1.velocity", "must move"),
        ('name = "platen"', 'name = "floor"', "walls.1.name", "names must be unique"),
        ('normal = [0, 0, 2]', 'normal = [0, 0, 2]\nstop_after_rupture = "1 mm"', "walls.0.stop_after_rupture",
         'only a wall with role = "loading"'),
        ('stop_displacement = "4 mm"', 'stop_displacement = "4 mm"\nstop_after_rupture = "-1 mm"',
         "walls.1.stop_after_rupture", ">= 0"),
        ('material = "steel"\n[[walls]]', 'material = "steel"\nrole = "loading"\nstop_displacement = 0.001\n'
                                          'velocity = [0, 0, 1]\n[[walls]]', "walls.1.role", "at most one"),
        ('disk_radius = "0.78 mm"', 'disk_radius = "0.78 mm"\ndisk_radius_scale = 1.0', "bond",
         "exactly one of disk_radius"),
        ('disk_radius = "0.78 mm"\n', "", "bond", "exactly one of disk_radius"),
        ('critical_shear_stress = "1 MPa"\n', "", "bond.critical_shear_stress", "missing required key"),
        ('disk_radius = "0.78 mm"', 'disk_radius = "0.78 mm"\nseparation_factor = 1.05', "bond.separation_factor",
         "no effect without break_on_separation"),
        ('disk_radius = "0.78 mm"', 'disk_radius = "0.78 mm"\nbreak_on_separation = true\nseparation_factor = 0.9',
         "bond.separation_factor", ">= 1"),
    ],
)
def test_stalk_scene_errors(tmp_path, old, new, key, fragment):
    message = error_of(tmp_path, edited(STALK_SCENE, (old, new)))
    assert key in message
    assert fragment in message


def test_elliptical_stalk_bounding_check_follows_builder_orientation(tmp_path):
    # axis "y" maps the section's first axis (2a) to global z, axis "x" maps it to global y
    text = edited(STALK_SCENE, ('axis = "y"', 'axis = "y"\naxes = ["16 mm", "14 mm"]'))
    assert "crosses wall 'floor'" in error_of(tmp_path, text)  # 8 mm semi-axis, centre 7.5 mm up
    scene = load_scene(write(tmp_path, text.replace('axis = "y"', 'axis = "x"')))  # 7 mm semi-axis in z
    assert scene.bodies[0].axes_m == pytest.approx((0.016, 0.014))
    raised = edited(text, ('center = [0, 0, "7.5 mm"]', 'center = [0, 0, "8 mm"]'),
                    ('point = [0, 0, "15.5 mm"]', 'point = [0, 0, "16 mm"]'))
    assert load_scene(write(tmp_path, raised)).bodies[0].center_m[2] == pytest.approx(0.008)


def test_stalk_along_wall_normal_uses_its_length(tmp_path):
    # axis along z: the stalk spans center +- length/2 in z, so 7.5 mm above the floor is too low
    text = edited(STALK_SCENE, ('axis = "y"', 'axis = "z"'), ('point = [0, 0, "15.5 mm"]', 'point = [0, 0, "30 mm"]'))
    assert "crosses wall 'floor'" in error_of(tmp_path, text)
    text = edited(text, ('center = [0, 0, "7.5 mm"]', 'center = [0, 0, "9.9 mm"]'))
    assert load_scene(write(tmp_path, text)).bodies[0].axis == "z"


# ---------------------------------------------------------------- overrides


def test_override_forms(tmp_path):
    path = write(tmp_path, STALK_SCENE)
    scene = load_scene(path, [
        "interactions.0.restitution=0.7",
        'simulation.dt="2e-7 s"',
        "bond.disk_radius=0.8 mm",
        "simulation.gravity=[0,0,-9.81]",
        "simulation.threads=2",           # not in the file, allowed by the schema
        "bodies.0.pith.small.sd=0.04 mm",
        "walls.1.velocity.2=-20 mm/min",  # one element of a list
        "bodies.0.cache=false",
        "output.snapshots=5",
    ])
    assert scene.interactions[0].restitution == 0.7
    assert scene.simulation.dt_s == pytest.approx(2e-7)
    assert scene.bond.disk_radius_m == pytest.approx(0.8e-3)
    assert scene.simulation.gravity_m_per_s2 == (0.0, 0.0, -9.81)
    assert scene.simulation.threads == 2
    assert scene.bodies[0].small.sd_radius_m == pytest.approx(0.04e-3)
    assert scene.walls[1].velocity_m_per_s[2] == pytest.approx(-0.02 / 60)
    assert scene.bodies[0].cache is False
    assert scene.output.snapshots == 5
    assert scene.document["simulation"]["dt"] == "2e-7 s"
    # the file itself is untouched
    assert load_scene(path).interactions[0].restitution == 0.5


def test_separation_factor_defaults_to_the_bonding_range(tmp_path):
    base = edited(STALK_SCENE, ('disk_radius = "0.78 mm"', 'disk_radius = "0.78 mm"\nbreak_on_separation = true'))
    assert load_scene(write(tmp_path, base)).bond.separation_factor is None
    scene = load_scene(write(tmp_path, base), ["bond.separation_factor=1.04"])
    assert scene.bond.separation_factor == pytest.approx(1.04)


def test_override_mapping(tmp_path):
    scene = load_scene(write(tmp_path, EXAMPLE), {"bodies.0.radii": ["5 mm"], "simulation.seed": 7})
    assert scene.bodies[0].radii_m == (0.005,)
    assert scene.simulation.seed == 7


def test_apply_overrides_returns_a_copy():
    document = {"simulation": {"dt": 1e-7}}
    result = apply_overrides(document, ["simulation.dt=3e-7", "output.vtk=2"])
    assert result == {"simulation": {"dt": 3e-7}, "output": {"vtk": 2}}
    assert document == {"simulation": {"dt": 1e-7}}


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("simulaton.dt=1", "unknown key 'simulaton'; did you mean 'simulation'?"),
        ("simulation.dtt=1", "did you mean 'simulation.dt'?"),
        ("interactions.5.restitution=0.5", "index 5 is out of range"),
        ("interactions.x.restitution=0.5", "'x' is not an index"),
        ("bodies.0.diameter=1", 'only for kind = "stalk"'),
        ("materials.glass.densty=1", "did you mean 'materials.glass.density'?"),
        ("simulation.dt", "expected KEY=VALUE"),
        ("simulation.dt.x=1", "has no sub-key 'x'"),
    ],
)
def test_bad_override_paths(tmp_path, override, fragment):
    message = error_of(tmp_path, EXAMPLE, [override])
    assert fragment in message
    assert "--set" in message


def test_override_value_errors_mention_set(tmp_path):
    message = error_of(tmp_path, EXAMPLE, ["interactions.0.restitution=1.5"])
    assert message.startswith("interactions.0.restitution in ")
    assert "(set by --set)" in message


# ---------------------------------------------------------------- hash


def test_scene_hash_ignores_formatting_but_not_content(tmp_path):
    base = scene_hash(load_scene(write(tmp_path, EXAMPLE, "a.toml")))
    assert len(base) == 16 and int(base, 16) >= 0
    # reordered sections, comments and spacing: same document
    sections = EXAMPLE.split("[[walls]]")
    reordered = "# a comment\n[[walls]]" + sections[1] + "\n\n" + sections[0]
    assert scene_hash(load_scene(write(tmp_path, reordered, "b.toml"))) == base
    assert scene_hash(load_scene(write(tmp_path, EXAMPLE, "a.toml"), ["simulation.seed=2"])) != base


def test_scene_hash_covers_referenced_files(tmp_path):
    _copy_data(tmp_path, "packing.csv", "bonds.csv")
    path = write(tmp_path, PARTICLE_FILE_SCENE, "scenes/x.toml")
    before = scene_hash(load_scene(path))
    with open(tmp_path / "data" / "bonds.csv", "a") as fh:
        fh.write("2,3\n")
    after = scene_hash(load_scene(path))
    assert before != after


def test_scene_hash_is_of_the_si_values_not_their_spelling(tmp_path):
    # issue 16: 3.2e7 and "32000000 N/m^3" (or "0.78 mm" and 7.8e-4) are one scene, and a
    # default written out is the default left out
    spelled = [
        STALK_SCENE,
        edited(STALK_SCENE, ('"4.61e7 N/m^3"', "4.61e7"), ('"0.78 mm"', "7.8e-4"),
               ('gravity = [0, 0, "-9.81 m/s^2"]', "gravity = [0, 0, -9.81]\ndt_fraction = 0.2")),
        edited(STALK_SCENE, ('"4.61e7 N/m^3"', '"46100000 N/m^3"'), ('"0.78 mm"', '"780 um"'),
               ('"1 MPa"', '"1e6 Pa"')),
    ]
    hashes = {scene_hash(load_scene(write(tmp_path, text, f"s{k}.toml"))) for k, text in enumerate(spelled)}
    assert len(hashes) == 1
    path = write(tmp_path, STALK_SCENE, "s.toml")
    (first,) = hashes
    assert scene_hash(load_scene(path, ["bond.normal_stiffness_per_area=46100000 N/m^3"])) == first
    # a different value is a different scene, down to the last digit of a spelled value
    assert scene_hash(load_scene(path, ["bond.normal_stiffness_per_area=4.62e7"])) != first
    assert scene_hash(load_scene(path, ['bond.disk_radius="0.781 mm"'])) != first


def test_scene_digest_covers_the_bytes_of_a_named_particle_file(tmp_path):
    _copy_data(tmp_path, "packing.csv", "bonds.csv")
    path = write(tmp_path, PARTICLE_FILE_SCENE, "scenes/x.toml")
    before = scene_digest(load_scene(path))
    packing = tmp_path / "data" / "packing.csv"
    packing.write_text(packing.read_text() + "# a comment: same spheres, other bytes\n")
    assert scene_digest(load_scene(path)) != before


# ---------------------------------------------------------------- robustness

WEIRD_VALUES = ["abc", "", -1, 0, 1.5, 1e300, [], {}, True, "1 m", "2 s", [1, 2], [[1, 2, 3]], {"a": 1},
                float("nan"), "[1, 2, 3] m"]


def _key_paths(node, prefix=()):
    """Every key path in a document: leaves, tables and array-of-table entries."""
    if prefix:
        yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _key_paths(v, prefix + (k,))
    elif isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        for k, v in enumerate(node):
            yield from _key_paths(v, prefix + (k,))


@pytest.mark.parametrize("text", [EXAMPLE, STALK_SCENE], ids=["example", "stalk"])
def test_any_bad_value_gives_scene_error_not_a_crash(tmp_path, text):
    import copy
    import tomllib

    from tdem.scene.load import scene_from_document

    document = tomllib.loads(text)
    checked = 0
    for path in _key_paths(document):
        for weird in WEIRD_VALUES:
            mutated = copy.deepcopy(document)
            target = mutated
            for segment in path[:-1]:
                target = target[segment]
            target[path[-1]] = weird
            try:
                scene_from_document(mutated, str(tmp_path / "x.toml"))
            except SceneError as err:
                message = str(err)
                assert "x.toml" in message and "\n" not in message
            checked += 1
    assert checked > 100


def test_key_table_covers_every_schema_field():
    """A field added to schema.py without a TOML key would be unreachable from scene files."""
    from tdem.scene import load, schema

    def fields(cls):
        return {f.name for f in dataclasses.fields(cls)}

    def keyed(table):
        return {node.field for node in table.keys.values() if isinstance(node, load.Key)}

    assert keyed(load.SIMULATION) == fields(schema.SimulationConfig)
    assert keyed(load.MATERIAL) == fields(schema.Material) - {"name"}  # the name is the table's name
    assert keyed(load.INTERACTION) == fields(schema.Interaction)
    assert keyed(load.BOND) == fields(schema.BondConfig)
    assert keyed(load.WALL) == fields(schema.Wall)
    assert keyed(load.OUTPUT) == fields(schema.OutputConfig)
    assert keyed(load.PARTICLES) == fields(schema.ParticleBody) - {"materials"}  # from the file's column
    assert keyed(load.STALK) | keyed(load.PITH) | {"small", "large"} == fields(schema.StalkBody)
    assert {k.field for k in load.PITH_MODE.keys.values()} == fields(schema.PithMode)


def test_scene_hash_does_not_depend_on_where_the_scene_lives(tmp_path):
    for folder in ("one", "two/deeper"):
        _copy_data(tmp_path / folder, "packing.csv", "bonds.csv")
        write(tmp_path / folder, PARTICLE_FILE_SCENE, "scenes/x.toml")
    first = scene_hash(load_scene(tmp_path / "one" / "scenes" / "x.toml"))
    assert first == scene_hash(load_scene(tmp_path / "two" / "deeper" / "scenes" / "x.toml"))


# --------------------------------------------------------------------------- [calibration]

def _with_calibration(tmp_path, table: str):
    from tdem.scene import load_scene

    src = (Path(__file__).resolve().parents[1] / "scenes" / "orss_mini.toml").read_text()
    path = tmp_path / "scene.toml"
    path.write_text(src + "\n[calibration]\n" + table + "\n")
    return path, load_scene


def test_calibration_table_lists_the_keys_to_fit(tmp_path):
    from tdem.loop.loop import default_free

    path, load_scene = _with_calibration(
        tmp_path, 'free = ["bond.normal_stiffness_per_area", "interactions.0.static_friction"]')
    scene = load_scene(path)
    assert scene.calibration_free == ("bond.normal_stiffness_per_area", "interactions.0.static_friction")
    free = default_free(path)
    assert [p.name for p in free] == list(scene.calibration_free)
    # each about the scene's own value
    doc = tomllib.loads(path.read_text())
    mu = doc["interactions"][0]["static_friction"]
    assert free[1].lower < mu < free[1].upper


@pytest.mark.parametrize("table, message", [
    ('free = ["bond.no_such_key"]', "calibration.free.0.*does not set it"),
    ('free = ["bond.break_on_separation"]', "is not a number"),
    ('free = "bond.disk_radius"', "expected a list of scene keys"),
    ('free = ["bond.disk_radius", "bond.disk_radius"]', "twice"),
    ('fre = ["bond.disk_radius"]', "did you mean 'calibration.free'"),
])
def test_calibration_table_refuses_keys_it_cannot_fit(tmp_path, table, message):
    path, load_scene = _with_calibration(tmp_path, table)
    with pytest.raises(SceneError, match=message):
        load_scene(path)
