"""A CAN stage in software: two CiA 402 drives and a force sensor on a python-can bus.

It speaks the real protocols (SDO, NMT, heartbeat, EMCY, PDO on SYNC, the ATI
CANOEM request/response frames, SocketCAN error frames), so the host code in
:mod:`stagectl.hardware.can` runs unchanged against it. The stage itself is
the simulator's physics (:class:`stagectl.sim.rig.SimRig`), advanced on SYNC.
"""
