"""What the region code of a sphere means.

The specimen builder writes it (``Assembly.region``), the set-up and the
bond law read it (cortex bonds get the cortex factors), the viewer colours
by it. Defined here, with no imports, so the engine can use it without
depending on the builder.
"""
REGION_FREE, REGION_CORTEX, REGION_PITH = 0, 1, 2
REGION_NAMES = {REGION_FREE: "free", REGION_CORTEX: "cortex", REGION_PITH: "pith"}
