"""The web layer: the HTTP API and the viser dashboard, over the bridge only.

It reaches control only through :class:`stagectl.daemon.bridge.StageBridge`.
"""
