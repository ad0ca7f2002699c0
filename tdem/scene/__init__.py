"""Scene files: TOML -> validated, SI-unit dataclasses (schema.py declares every key; load.py reads them)."""
from tdem.scene.load import (apply_overrides, canonical_scene, document_value, load_scene, scene_digest,
                             scene_from_document, scene_hash)

__all__ = ["load_scene", "scene_hash", "scene_digest", "canonical_scene", "apply_overrides",
           "scene_from_document", "document_value"]
