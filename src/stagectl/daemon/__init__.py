"""The daemon: a timed control process, its supervisor, recording, and the bridge."""
