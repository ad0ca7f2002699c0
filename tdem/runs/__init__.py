"""One way to run many simulations: spec, key, executor, store, summary.

- :class:`tdem.runs.spec.RunSpec`: a scene, its ``--set`` overrides, an id; its key;
- :mod:`tdem.runs.key`: what a run computes, as one key (canonical SI scene,
  the files it names, the code hash);
- :class:`tdem.runs.executor.Executor`: in this process, a local spawn pool,
  Dask or batched ensembles, with an injectable runner;
- :mod:`tdem.runs.store`: the sweep's SQLite table and the loop's folder cache;
- :class:`tdem.runs.summary.RunSummary`: ``summary.json`` as a typed record.

Nothing here imports Taichi: the default runner imports :mod:`tdem.run` in
the worker that runs it.
"""
