"""Scene files: TOML -> validated, SI-unit dataclasses (see schema.py)."""
from tdem.scene.load import (apply_overrides, canonical_scene, load_scene, scene_digest, scene_from_document,
                             scene_hash)

__all__ = ["load_scene", "scene_hash", "scene_digest", "canonical_scene", "apply_overrides",
           "scene_from_document"]
