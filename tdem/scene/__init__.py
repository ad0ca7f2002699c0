"""Scene files: TOML -> validated, SI-unit dataclasses (see schema.py)."""
from tdem.scene.load import apply_overrides, load_scene, scene_from_document, scene_hash

__all__ = ["load_scene", "scene_hash", "apply_overrides", "scene_from_document"]
