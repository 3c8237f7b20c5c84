"""The CAN backend: CiA 301/402 servo drives and a CAN force sensor.

- :mod:`.eds` reads a drive's EDS/DCF and says whether it holds what the backend needs;
- :mod:`.busload` computes the bus load of one control cycle, worst-case stuffing included;
- :mod:`.bus` opens the python-can bus and watches its error frames and counters;
- :mod:`.cia402` brings one drive up to OPERATION ENABLED in CSP and runs it per SYNC;
- :mod:`.sensors` reads the force sensor: a CANopen TPDO or an ATI-style raw-CAN protocol;
- :mod:`.driver` puts them behind the driver interface.

The software rig these talk to when there is no hardware is :mod:`stagectl.emulator`.
"""
