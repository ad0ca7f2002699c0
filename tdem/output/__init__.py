"""The files a run writes: curve and wall forces, final state, viewer snapshots, VTK.

The headless runner (tdem.run) and the viewer both import these writers;
neither imports the other. Every file is written atomically (tdem.io).
"""
