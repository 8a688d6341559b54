"""Rerun dashboard: a non-blocking subscriber to the proxy's events.

Public API (import the submodules; this package stays import-light, no Rerun SDK at import time):

- ``safecontract.dashboard.sink.RerunSink(bus, outputs, ...)``: ``start()``, ``close()``,
  ``dropped``, ``stats()``, ``web_url``, ``grpc_url``.
- ``safecontract.dashboard.cli_args.add_rerun_arguments(parser)`` /
  ``start_sink_from_args(args, bus, app_id=...)``: the repeatable ``--rerun`` option.
- ``safecontract.dashboard.outputs.OutputSpec``: ``web``, ``spawn``, ``connect [URL]``, ``save FILE.rrd``.
- ``safecontract.dashboard.layout``: entity paths, timelines and the entity budget.
- ``safecontract.dashboard.readback.read_recording(path)``: a recording's rows, via ``RrdReader``.
"""
