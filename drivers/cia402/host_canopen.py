"""The canopen adapter of the host drive: SDO without a Notifier thread, and clear SDO errors.

canopen's Network, RemoteNode and SdoClient are kept, with two seams replaced (STYLE.md "notify
seam"): outbound frames go through the owning bus's send (counters + frame sink), and the SDO
client waits for its response by pumping the bus itself (the owner's pump dispatches every
other frame it meets to the cyclic decoder). `DriveSdo` is one drive's object access on top,
turning canopen's exceptions into the drivers exception tree with node, object and cause.
"""
from __future__ import annotations

import queue
import struct
import time
from contextlib import contextmanager
from typing import Callable, Iterator

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoClient, SdoCommunicationError, SdoVariable
from canopen.sdo.constants import REQUEST_DOWNLOAD, REQUEST_UPLOAD, RESPONSE_ABORTED

from drivers.cia402.objects import Cia402Joint
from drivers.errors import ConfigurationError, DriveError, DriveTimeoutError

#: tries per SDO request (canopen's MAX_RETRIES counts tries, not retries)
SDO_ATTEMPTS = 3

#: pump(done, deadline): receive and dispatch frames until done() or the deadline; True if done
Pump = Callable[[Callable[[], bool], float], bool]


class PumpedSdoClient(SdoClient):
    """canopen's SDO client, waiting for responses by pumping the bus instead of a thread."""

    def __init__(self, rx_cobid: int, tx_cobid: int, od, pump: Pump):
        super().__init__(rx_cobid, tx_cobid, od)
        self._pump = pump
        self.last_object = (0, 0)  # (index, subindex) of the last initiated transfer

    def send_request(self, request) -> None:
        if request[0] & 0xE0 in (REQUEST_UPLOAD, REQUEST_DOWNLOAD):
            self.last_object = struct.unpack_from("<HB", bytes(request), 1)
        super().send_request(request)

    def read_response(self) -> bytes:
        self._pump(lambda: not self.responses.empty(), time.monotonic() + self.RESPONSE_TIMEOUT)
        try:
            response = self.responses.get_nowait()
        except queue.Empty:
            raise SdoCommunicationError("No SDO response received") from None
        if response[0] == RESPONSE_ABORTED:
            raise SdoAbortedError(struct.unpack_from("<L", response, 4)[0])
        return response


class HostNode(canopen.RemoteNode):
    """RemoteNode whose SDO channel is a PumpedSdoClient."""

    def __init__(self, node_id: int, eds: str, pump: Pump, sdo_timeout: float) -> None:
        self._pump = pump
        self._sdo_timeout = sdo_timeout
        super().__init__(node_id, eds)

    def add_sdo(self, rx_cobid, tx_cobid):
        client = PumpedSdoClient(rx_cobid, tx_cobid, self.object_dictionary, self._pump)
        client.RESPONSE_TIMEOUT = self._sdo_timeout
        # a lost frame on a noisy bus must not fail commissioning: expedited requests are
        # idempotent, so resend up to SDO_ATTEMPTS times before giving up
        client.MAX_RETRIES = SDO_ATTEMPTS
        self.sdo_channels.append(client)
        if self.has_network():
            self.network.subscribe(client.tx_cobid, client.on_response)
        return client


class HostNetwork(canopen.Network):
    """canopen Network whose outbound frames go through the owning bus's send (Cia402Bus._send)."""

    def __init__(self, bus: can.BusABC, send: Callable[[int, bytes, bool], None]) -> None:
        super().__init__(bus)
        self._send_frame = send

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._send_frame(can_id, bytes(data), remote)

    def send_periodic(self, *args, **kwargs):  # noqa: D401 - never used by the host
        raise DriveError("Cia402Bus paces every frame itself; canopen periodic tasks are not used")


class DriveSdo:
    """One drive's objects over SDO (start-up / commissioning; not for the cyclic path).

    Why a wrapper: canopen raises its own exceptions without the node or the object; every
    error here is a DriveError naming the node, the joint and the object.
    """

    def __init__(self, joint: Cia402Joint, node: HostNode, *, sdo_timeout: float, eds: str) -> None:
        self.joint = joint
        self.node = node
        self._sdo_timeout = sdo_timeout
        self._eds = eds

    @contextmanager
    def errors(self, action: str) -> Iterator[None]:
        """canopen's SDO abort -> ConfigurationError, no answer -> DriveTimeoutError."""
        joint, client = self.joint, self.node.sdo
        try:
            yield
        except SdoAbortedError as err:
            index, sub = client.last_object
            text = SdoAbortedError.CODES.get(err.code, "unknown abort code")
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): SDO {action} of object 0x{index:04X}:{sub:02X} "
                f"aborted with 0x{err.code:08X} ({text})"
            ) from err
        except SdoCommunicationError as err:
            index, sub = client.last_object
            raise DriveTimeoutError(
                f"node {joint.node_id} ({joint.name}): no SDO response for object 0x{index:04X}:{sub:02X} "
                f"within {self._sdo_timeout} s ({action})"
            ) from err

    def variable(self, index: int, subindex: int) -> SdoVariable:
        """The EDS entry of an object; ConfigurationError if the EDS has none."""
        try:
            obj = self.node.sdo[index]
            return obj if isinstance(obj, SdoVariable) else obj[subindex]
        except KeyError:
            joint = self.joint
            raise ConfigurationError(
                f"node {joint.node_id} ({joint.name}): object 0x{index:04X}:{subindex:02X} is not in {self._eds}"
            ) from None

    def read(self, index: int, subindex: int = 0) -> int:
        """SDO upload."""
        var = self.variable(index, subindex)
        with self.errors("read"):
            return var.raw

    def write(self, index: int, subindex: int, value: int) -> None:
        """SDO download."""
        var = self.variable(index, subindex)
        with self.errors("write"):
            var.raw = value
