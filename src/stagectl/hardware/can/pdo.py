"""Map a node's first RPDO and TPDO through canopen's PDO API, then read them back.

Every other PDO of the node is disabled, so nothing else competes for the
bus. Both are synchronous (transmission type 1: every SYNC). After saving,
the configuration is read back from the device and compared: a drive that
refuses an entry or keeps a fixed layout must not be run on a layout the
host only believes in. canopen's own receive handlers are then dropped: the
host decodes these frames itself, with a struct built for this layout.
"""

from __future__ import annotations

import canopen
from canopen.pdo.base import PdoBase

from stagectl.hardware.interface import DriverError

Entries = tuple[tuple[int, int, int], ...]  # (index, subindex, bits)


def _write(maps: PdoBase, cob: int, entries: Entries | None) -> None:
    for n, m in maps.items():
        m.enabled = n == 1 and entries is not None
        if not m.enabled or entries is None:
            continue
        m.clear()
        for index, sub, bits in entries:
            m.add_variable(index, sub, bits)
        m.cob_id = cob
        m.trans_type = 1


def map_pdos(
    network: canopen.Network,
    node: canopen.RemoteNode,
    what: str,
    rpdo: tuple[int, Entries] | None,
    tpdo: tuple[int, Entries],
) -> None:
    """``rpdo``/``tpdo`` are (COB-ID, entries), ``rpdo`` None for a node that only sends;
    ``what`` names the device in errors."""
    rpdo_cob, rpdo_entries = rpdo if rpdo is not None else (0, None)
    plan: list[tuple[PdoBase, int, Entries | None]] = [
        (node.rpdo, rpdo_cob, rpdo_entries),
        (node.tpdo, tpdo[0], tpdo[1]),
    ]
    try:
        for maps, cob, entries in plan:
            if len(maps):  # the PDOs this node's object dictionary has
                maps.read()
                _write(maps, cob, entries)
                maps.save()
                maps.read()
    except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
        raise DriverError(f"{what}: PDO mapping failed: {exc}") from None
    for maps, cob, entries in plan:
        if entries is None:
            continue
        m = maps[1]
        got = tuple((v.index, v.subindex, v.length) for v in m)
        if not m.enabled or m.cob_id != cob or got != entries or m.trans_type != 1:
            raise DriverError(
                f"{what}: PDO mapping read back differs from what was written"
                f" (COB-ID 0x{m.cob_id or 0:X}, entries {got})"
            )
        network.unsubscribe(m.cob_id, m.on_message)
