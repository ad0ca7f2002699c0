"""tdem: discrete element simulation of bonded-particle crop stalks.

The small public API:

>>> from tdem import load_scene, Simulation
>>> scene = load_scene("scenes/orss_mini.toml")
>>> sim = Simulation.from_scene(scene)
>>> sim.step(100)

Taichi is initialised lazily by the first Simulation, never at import.
"""
__version__ = "0.1.0"


def load_scene(path, overrides=None):
    from tdem.scene.load import load_scene as _load

    return _load(path, overrides)


def __getattr__(name):
    if name == "Simulation":
        from tdem.engine.simulation import Simulation

        return Simulation
    raise AttributeError(name)
