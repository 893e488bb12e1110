"""The live Rerun dashboard of a cmda run: an observer of its telemetry (docs/dashboard.md).

Four modules, each in its room (nothing is re-exported here, so that importing
:mod:`cmda.dashboard.mapping` does not import rerun):

* :mod:`cmda.dashboard.mapping` -- telemetry messages -> column batches, entity names, bounds and
  styles as plain data (NumPy only, no rerun);
* :mod:`cmda.dashboard.blueprint` -- the default layout and the static styles as Rerun archetypes,
  pure functions of names;
* :mod:`cmda.dashboard.sinks` -- the ``Recording`` (one ``rr.RecordingStream`` per run with its
  file / gRPC / spawned-viewer sinks, or nothing for mode ``none``) and the web viewer process;
* :mod:`cmda.dashboard.app` -- ``Dashboard`` (decode, map, record) and ``run_dashboard`` (attach it
  to a transport).

Imports: app -> sinks | blueprint -> mapping. Only sinks and blueprint import rerun.
"""
