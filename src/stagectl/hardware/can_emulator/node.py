"""An emulated CANopen slave: canopen's LocalNode plus the PDO service it lacks.

canopen's LocalNode serves SDO, NMT and heartbeat but does not run PDOs. This
adds them as CiA 301 says: when the node goes OPERATIONAL it reads the PDO
configuration the master wrote by SDO from its own object dictionary;
synchronous RPDOs are stored on reception and applied at the next SYNC,
event-driven ones (transmission type 254/255) on reception;
synchronous TPDOs are built at SYNC from the live object values (read
callbacks), every n-th SYNC as the transmission type says.
"""

from __future__ import annotations

from typing import Any

import canopen

PdoEntries = list[tuple[int, int, int]]  # (index, subindex, bits)
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
ASYNC_TRANSMISSION = 254  # CiA 301: 254/255 event-driven; 0-240 synchronous


class EmulatedNode:
    def __init__(self, network: canopen.Network, node_id: int, eds_path: str) -> None:
        self.node = canopen.LocalNode(node_id, canopen.import_od(eds_path, node_id))
        self.id = node_id
        self.network = network
        network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(0, self._on_nmt)
        self.silent = False  # injected: sends nothing any more
        self.syncs = 0
        self._rpdos: list[tuple[int, PdoEntries]] = []
        self._tpdos: list[tuple[int, int, PdoEntries]] = []
        self._pending: dict[int, bytes] = {}
        self._async: set[int] = set()  # RPDOs with transmission type 254/255

    def boot(self) -> None:
        self.node.nmt.state = "INITIALISING"  # sends the boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"

    def stop_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def stored(self, index: int, sub: int) -> int:
        """An object's value as the master would read it (unsigned, little-endian)."""
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def stored_signed(self, index: int, sub: int) -> int:
        """A signed object's value (INTEGER8/16/32: 0x6098, 0x607C)."""
        return int.from_bytes(self.node.get_data(index, sub), "little", signed=True)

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
        for index in list(store):
            if application or 0x1000 <= index <= 0x1FFF:
                del store[index]
        self._rpdos, self._tpdos, self._pending = [], [], {}
        self._on_reset(application)
        EmulatedNode.boot(self)  # the device's own boot() would move it: the axis stays put

    def _entries(self, map_index: int) -> PdoEntries:
        out = []
        for sub in range(1, self.stored(map_index, 0) + 1):
            v = self.stored(map_index, sub)
            out.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))
        return out

    def _load_pdo_config(self) -> None:
        """Read the mapping the master wrote; an invalid COB-ID (bit 31) means unused."""
        od = self.node.object_dictionary
        self._rpdos, self._tpdos, self._async = [], [], set()
        for n in range(512):
            if 0x1400 + n not in od:
                break
            cob = self.stored(0x1400 + n, 1)
            if not cob & 0x80000000:
                self._rpdos.append((cob & 0x7FF, self._entries(0x1600 + n)))
                if self.stored(0x1400 + n, 2) >= ASYNC_TRANSMISSION:
                    self._async.add(cob & 0x7FF)
                self.network.subscribe(cob & 0x7FF, self._on_rpdo)
        for n in range(512):
            if 0x1800 + n not in od:
                break
            cob = self.stored(0x1800 + n, 1)
            if not cob & 0x80000000:
                every = self.stored(0x1800 + n, 2)
                self._tpdos.append((cob & 0x7FF, every, self._entries(0x1A00 + n)))

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.operational:
            return
        if can_id in self._async:  # event-driven (254/255): applied on reception
            entries = next(e for cob, e in self._rpdos if cob == can_id)
            self._apply(bytes(data), entries)
        else:
            self._pending[can_id] = bytes(data)  # synchronous: applied at SYNC

    def apply_rpdos(self) -> None:
        """At SYNC: write what the synchronous RPDOs carried into the objects."""
        self.syncs += 1
        for cob, entries in self._rpdos:
            data = self._pending.pop(cob, None)
            if data is not None:
                self._apply(data, entries)

    def _apply(self, data: bytes, entries: PdoEntries) -> None:
        """An RPDO's bytes into its mapped objects (the write callbacks run)."""
        offset = 0
        for index, sub, bits in entries:
            size = bits // 8
            chunk = data[offset : offset + size]
            offset += size
            if len(chunk) == size:
                self.node.set_data(index, sub, chunk)

    def transmit(self) -> None:
        """At SYNC: send the TPDOs due now, from the live object values."""
        if not self.operational or self.silent:
            return
        for cob, every, entries in self._tpdos:
            if not 1 <= every <= 240 or self.syncs % every:
                continue
            data = b"".join(self.node.get_data(i, s)[: bits // 8] for i, s, bits in entries)
            self.network.send_message(cob, data)
