"""The web layer: HTTP API (and, with issue #4, the viser dashboard).

It reaches control only through :class:`stagectl.daemon.bridge.StageBridge`.
"""
