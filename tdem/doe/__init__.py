"""Design of experiments: study files, designs, resumable sweeps, ANOVA / response surfaces,
desirability optimisation and the screening -> path -> CCD calibration chain.

Entry points: :func:`tdem.doe.sweep.run_study`, :func:`tdem.doe.report.analyze`,
:func:`tdem.doe.optimize.optimize_target`, :func:`tdem.doe.calibrate.calibrate`.
Nothing here imports the engine (or Taichi) until a run is executed.
"""
