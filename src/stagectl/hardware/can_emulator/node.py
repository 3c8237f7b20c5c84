"""An emulated CANopen slave: canopen's LocalNode, with its PDO maps run.

canopen's LocalNode serves SDO, NMT and heartbeat, and holds PDO maps
(``node.rpdo``, ``node.tpdo``) but never runs them. This runs them as CiA 301
says: when the node goes OPERATIONAL, canopen's ``PdoMap.read`` reads the
configuration the master wrote by SDO from the node's own object dictionary
(and subscribes the enabled RPDOs); a synchronous RPDO received is applied at
the next SYNC, an event-driven one (transmission type 254/255) on reception,
each mapped entry written into its object (the write callbacks run);
synchronous TPDOs are filled at SYNC from the live object values (read
callbacks), every n-th SYNC as the transmission type says.
"""

from __future__ import annotations

from typing import Any

import canopen
from canopen.pdo import PdoMap

NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
ASYNC_TRANSMISSION = 254  # CiA 301: 254/255 event-driven; 0-240 synchronous


class EmulatedNode:
    def __init__(self, network: canopen.Network, node_id: int, eds_path: str) -> None:
        self.node = canopen.LocalNode(node_id, canopen.import_od(eds_path, node_id))
        self.id = node_id
        self.network = network
        network.add_node(self.node)
        # CiA 301: in NMT STOPPED a node serves no SDO (only NMT and its heartbeat);
        # canopen's LocalNode answers in every state, so its server sits behind a gate
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo_request)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(0, self._on_nmt)
        self.silent = False  # injected: sends nothing any more
        self.syncs = 0
        self.rpdos: list[PdoMap] = []  # the enabled maps, as read at the last NMT start
        self.tpdos: list[PdoMap] = []
        self._pending: set[PdoMap] = set()  # synchronous RPDOs received since the last SYNC
        for m in self.node.rpdo.values():
            m.add_callback(self._on_rpdo)
        # settings(): read each SYNC, changed only by a write (SDO or RPDO) or a reset
        self._settings: dict[tuple[int, int], int] = {}
        store = self.node.set_data

        def set_data(index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
            store(index, subindex, data, check_writable)
            self._settings.pop((index, subindex), None)

        self.node.set_data = set_data  # type: ignore[method-assign]

    def boot(self) -> None:
        self.node.nmt.state = "INITIALISING"  # sends the boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"

    def stop_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    def _on_sdo_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.stopped:
            self.node.sdo.on_request(can_id, data, timestamp)

    @property
    def stopped(self) -> bool:
        """NMT STOPPED: no SDO, no PDO, no EMCY (CiA 301); NMT and heartbeat only."""
        return self.node.nmt.state == "STOPPED"

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def stored(self, index: int, sub: int) -> int:
        """An object's value as the master would read it (unsigned, little-endian)."""
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def setting(self, index: int, sub: int) -> int:
        """:meth:`stored`, for an object whose value only the master sets (no read hook
        of the device's gives it): kept until it is written or the node resets. Read at
        every SYNC (0x6065, 0x6066), canopen's lookup cost the rig 6 µs each."""
        key = (index, sub)
        value = self._settings.get(key)
        if value is None:
            value = self._settings[key] = self.stored(index, sub)
        return value

    def stored_signed(self, index: int, sub: int) -> int:
        """A signed object's value (INTEGER8/16/32: 0x6098, 0x607C)."""
        return int.from_bytes(self.node.get_data(index, sub), "little", signed=True)

    def stored_signed_or(self, index: int, sub: int, default: int) -> int:
        """A signed object's value, or ``default`` where the EDS has no such object."""
        if index not in self.node.object_dictionary:
            return default
        return self.stored_signed(index, sub)

    def stored_or_none(self, index: int, sub: int) -> int | None:
        try:
            return self.stored(index, sub)
        except Exception:  # noqa: BLE001 - canopen's SdoAbortedError or KeyError: not there
            return None

    # -- hooks for the device ---------------------------------------------------
    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        pass

    def _on_reset(self, application: bool) -> None:
        """A reset's effect on the device itself (a drive leaves its 402 state)."""

    # -- NMT and the PDO service -------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        if data[0] == 1:
            self._load_pdo_config()
        elif data[0] in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._reset(application=data[0] == NMT_RESET_NODE)

    def _reset(self, application: bool) -> None:
        """CiA 301 reset: parameters back to their power-on values (the communication
        area 0x1000-0x1FFF; with RESET NODE, all of them), then boot-up and
        PRE-OPERATIONAL, as a device does. canopen's LocalNode stops at INITIALISING,
        its heartbeat saying 0x00 for good."""
        store = self.node.data_store
        self._settings.clear()
        for index in list(store):
            if application or 0x1000 <= index <= 0x1FFF:
                del store[index]
        self.rpdos, self.tpdos, self._pending = [], [], set()
        self._on_reset(application)
        EmulatedNode.boot(self)  # the device's own boot() would move it: the axis stays put

    def _load_pdo_config(self) -> None:
        """canopen reads each map from the objects the master wrote (an invalid COB-ID,
        bit 31, leaves a map disabled) and subscribes the enabled RPDOs. A TPDO map
        read this way is subscribed too, to the node's own COB-ID: unsubscribed at
        once, since a slave does not receive what it transmits."""
        self.node.rpdo.read()
        self.node.tpdo.read()
        for m in self.node.tpdo.values():
            if m.enabled and m.cob_id is not None:
                self.network.unsubscribe(m.cob_id, m.on_message)
        self.rpdos = [m for m in self.node.rpdo.values() if m.enabled]
        self.tpdos = [m for m in self.node.tpdo.values() if m.enabled]
        self._pending = set()

    def _on_rpdo(self, m: PdoMap) -> None:
        if not self.operational or m not in self.rpdos:
            return
        if (m.trans_type or 0) >= ASYNC_TRANSMISSION:  # event-driven: applied on reception
            self._apply(m)
        else:
            self._pending.add(m)  # synchronous: its latest data applied at SYNC

    def apply_rpdos(self) -> None:
        """At SYNC: write what the synchronous RPDOs carried into the objects."""
        self.syncs += 1
        for m in self.rpdos:
            if m in self._pending:
                self._apply(m)
        self._pending = set()

    def _apply(self, m: PdoMap) -> None:
        """An RPDO's mapped entries into their objects (the write callbacks run); a
        frame too short for an entry leaves that object as it was."""
        bits = 8 * len(m.data)
        for var in m:
            if var.length and var.offset is not None and var.offset + var.length <= bits:
                self.node.set_data(var.index, var.subindex, bytes(var.get_data()))

    def transmit(self) -> None:
        """At SYNC: send the TPDOs due now, from the live object values."""
        if not self.operational or self.silent:
            return
        for m in self.tpdos:
            every = m.trans_type or 0
            if not 1 <= every <= 240 or self.syncs % every:
                continue
            for var in m:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex)[: var.length // 8])
            m.transmit()
