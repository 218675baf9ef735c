"""The NatNet 4.1 bitstream: the bytes of the packets a NatNet server sends and receives.

Written from OptiTrack's public NatNet documentation and the packet layout its open
clients parse. Every packet is a little-endian header ``message id (uint16), payload
bytes (uint16)`` and a payload. What this module makes:

- **server description** (``NAT_SERVERINFO``, the answer to a connect/ping): the host
  application's name (256 bytes, "OpenMoCap"), its version and the NatNet version (4
  bytes each), then the high-resolution clock's frequency (uint64, Hz), the data port
  (uint16), whether data goes by multicast (uint8) and the multicast group (4 bytes).
- **model definitions** (``NAT_MODELDEF``): a count, then datasets, each ``type (uint32),
  size (uint32), body``: marker sets (type 0: name, count, marker names) and rigid bodies
  (type 1: name, id, parent id, offset from the parent, then the markers: their offsets
  from the pivot, their active labels, their names).
- **frames of mocap data** (``NAT_FRAMEOFDATA``): frame number; marker sets (name and the
  positions of its markers, in the definition's order); unlabelled markers; rigid bodies
  (id, position, quaternion x y z w, mean marker error, parameters: bit 0 tracking
  valid); skeletons and assets (none); labelled markers (id = model id << 16 | marker id,
  position, size, parameters, residual); force plates and devices (none); then the
  suffix: timecode, timestamp (s), the three host-clock stamps -- camera mid-exposure,
  camera data received, transmit -- the precision (PTP) timestamp (0: not available),
  the frame's parameters (bit 1: the models changed) and an end-of-data tag. Every list
  after the frame number is ``count (uint32), bytes (uint32), items`` in NatNet 4.1.

Distances are in metres (NatNet's unit), axes the calibration's (Z up). Items of fixed
size are packed as numpy structured arrays: one call per list, not per marker.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from openmocap.bodies.model import RigidBody

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

NATNET_VERSION = (4, 1, 0, 0)
APP_NAME = "OpenMoCap"
APP_VERSION = (0, 1, 0, 0)
CLOCK_HZ = 1_000_000_000
"""The host clock's ticks per second: stamps are ``time.monotonic_ns()``."""

MAX_PAYLOAD = 0xFFFF
"""A payload's largest size: the header counts it in 16 bits."""

DATASET_MARKER_SET = 0
DATASET_RIGID_BODY = 1

MARKER_SIZE_M = 0.014
"""The markers' diameter sent with each labelled marker, m (SPEC section 6's 14 mm)."""

# Labelled markers' parameter bits (NatNet: occluded 0x01, point-cloud solved 0x02,
# model solved 0x04, has model 0x08, unlabelled 0x10, active 0x20).
MARKER_OCCLUDED = 0x01
MARKER_POINT_CLOUD_SOLVED = 0x02
MARKER_HAS_MODEL = 0x08
MARKER_UNLABELLED = 0x10

BODY_TRACKING_VALID = 0x01
FRAME_MODELS_CHANGED = 0x02

LABELLED_MARKER = np.dtype([("id", "<u4"), ("pos", "<f4", (3,)), ("size", "<f4"),
                            ("param", "<u2"), ("residual", "<f4")])
"""One labelled marker in a frame: 26 bytes."""
RIGID_BODY = np.dtype([("id", "<i4"), ("pos", "<f4", (3,)), ("rot", "<f4", (4,)),
                       ("error", "<f4"), ("param", "<u2")])
"""One rigid body in a frame: 38 bytes."""

_HEADER = struct.Struct("<HH")
_U32 = struct.Struct("<I")
_LIST = struct.Struct("<II")
_SUFFIX = struct.Struct("<IIdQQQIIHI")
"""Timecode, sub-timecode, timestamp (s), mid-exposure, data received, transmit (ticks),
precision seconds and fraction, parameters, end-of-data tag."""

TRANSMIT_FROM_END = _SUFFIX.size - struct.calcsize("<IIdQQ")
"""Where the transmit stamp starts, counted back from a frame packet's end (bytes)."""


class PacketError(ValueError):
    """A packet that is not a well-formed NatNet message."""


def message(kind: int, payload: bytes = b"") -> bytes:
    """A whole packet: the header of ``kind`` and ``payload``."""
    if len(payload) > MAX_PAYLOAD:
        raise PacketError(f"a NatNet payload holds at most {MAX_PAYLOAD} bytes, "
                          f"got {len(payload)}")
    return _HEADER.pack(kind, len(payload)) + payload


def parse_header(packet: bytes) -> tuple[int, bytes]:
    """(message id, payload) of a received packet; :class:`PacketError` if malformed
    (shorter than its header, or than the payload size the header gives). Bytes past the
    payload are left out: OptiTrack's sample client ends every request with a NUL that
    its header does not count."""
    if len(packet) < _HEADER.size:
        raise PacketError(f"{len(packet)} bytes: shorter than a header")
    kind, size = _HEADER.unpack_from(packet)
    payload = packet[_HEADER.size:_HEADER.size + size]
    if size != len(payload):
        raise PacketError(f"header says {size} payload bytes, the packet has {len(payload)}")
    return kind, payload


def _name(text: str) -> bytes:
    """A zero-terminated UTF-8 string (a NUL inside the name ends it early, so none is kept)."""
    return text.replace("\0", "").encode("utf-8") + b"\0"


def _ipv4(address: str | None) -> bytes:
    if not address:
        return bytes(4)
    import socket

    return socket.inet_aton(address)


def server_info(*, data_port: int, multicast_group: str | None = None,
                app_name: str = APP_NAME, app_version: Sequence[int] = APP_VERSION,
                clock_hz: int = CLOCK_HZ) -> bytes:
    """The ``NAT_SERVERINFO`` packet: the answer to a client's connect (ping)."""
    name = app_name.encode("utf-8")[:255].ljust(256, b"\0")
    payload = (name + bytes(app_version[:4]) + bytes(NATNET_VERSION)
               + struct.pack("<QHB", clock_hz, data_port, multicast_group is not None)
               + _ipv4(multicast_group))
    return message(NAT_SERVERINFO, payload)


@dataclass(frozen=True)
class Model:
    """What the model definitions describe: named marker sets and the rigid bodies.

    ``marker_sets`` is ``(name, marker names)`` per set; frames send each set's markers
    in that order. ``bodies`` are the rigid bodies, layouts in mm (sent in metres).
    """

    marker_sets: tuple[tuple[str, tuple[str, ...]], ...] = ()
    bodies: tuple[RigidBody, ...] = ()


def _dataset(kind: int, body: bytes) -> bytes:
    return _LIST.pack(kind, len(body)) + body


def _marker_set_description(name: str, markers: Sequence[str]) -> bytes:
    return _name(name) + _U32.pack(len(markers)) + b"".join(_name(m) for m in markers)


def _rigid_body_description(body: RigidBody) -> bytes:
    n = len(body.layout)
    offsets = ((body.layout - body.pivot) / 1000.0).astype("<f4")  # from the pivot, m
    return (_name(body.name) + struct.pack("<iifff", body.id, -1, 0.0, 0.0, 0.0)
            + _U32.pack(n) + offsets.tobytes() + np.zeros(n, "<i4").tobytes()
            + b"".join(_name(m) for m in body.markers))


def model_definitions(model: Model) -> bytes:
    """The ``NAT_MODELDEF`` packet of ``model``: its marker sets, then its rigid bodies."""
    datasets = [_dataset(DATASET_MARKER_SET, _marker_set_description(name, markers))
                for name, markers in model.marker_sets]
    datasets += [_dataset(DATASET_RIGID_BODY, _rigid_body_description(body))
                 for body in model.bodies]
    return message(NAT_MODELDEF, _U32.pack(len(datasets)) + b"".join(datasets))


def _list(count: int, items: bytes) -> bytes:
    return _LIST.pack(count, len(items)) + items


def labelled_markers(ids: np.ndarray, xyz_m: np.ndarray, params: np.ndarray,
                     residual_m: np.ndarray | None = None) -> np.ndarray:
    """The labelled-marker records of a frame: ``ids`` (k,) uint32, ``xyz_m`` (k, 3) m,
    ``params`` (k,) uint16, ``residual_m`` (k,) m (None: 0)."""
    records = np.zeros(len(ids), LABELLED_MARKER)
    records["id"] = ids
    records["pos"] = xyz_m
    records["size"] = MARKER_SIZE_M
    records["param"] = params
    if residual_m is not None:
        records["residual"] = residual_m
    return records


def rigid_bodies(ids: np.ndarray, position_m: np.ndarray, quaternion: np.ndarray,
                 error_m: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """The rigid-body records of a frame: (B,) ids, (B, 3) positions in m, (B, 4)
    quaternions x, y, z, w, (B,) mean marker errors in m, (B,) bool tracked. An untracked
    body is sent at the origin with the identity rotation and its tracking-valid bit
    clear (NaN would break many clients)."""
    tracked = np.asarray(tracked, bool)
    records = np.zeros(len(ids), RIGID_BODY)
    records["id"] = ids
    records["rot"][:, 3] = 1.0
    records["pos"][tracked] = np.asarray(position_m)[tracked]
    records["rot"][tracked] = np.asarray(quaternion)[tracked]
    records["error"][tracked] = np.asarray(error_m)[tracked]
    records["param"] = np.where(tracked, BODY_TRACKING_VALID, 0)
    return records


def frame_of_data(frame: int, *, marker_sets: Sequence[tuple[str, np.ndarray]] = (),
                  unlabelled_m: np.ndarray | None = None,
                  bodies: np.ndarray | None = None, markers: np.ndarray | None = None,
                  timestamp: float = 0.0, mid_exposure: int = 0, received: int = 0,
                  transmit: int = 0, models_changed: bool = False) -> bytearray:
    """The ``NAT_FRAMEOFDATA`` packet of one frame.

    ``marker_sets``: (name, (k, 3) positions in m) per set, in the model's order;
    ``unlabelled_m`` (u, 3) m; ``bodies`` from :func:`rigid_bodies`; ``markers`` from
    :func:`labelled_markers`; ``timestamp`` in s; the stamps in host-clock ticks
    (:data:`CLOCK_HZ`). A bytearray, so that :func:`stamp_transmit` can set the transmit
    stamp just before it is sent.
    """
    sets = b"".join(_name(name) + _U32.pack(len(xyz)) + np.asarray(xyz, "<f4").tobytes()
                    for name, xyz in marker_sets)
    unlabelled = np.zeros((0, 3), "<f4") if unlabelled_m is None else np.asarray(
        unlabelled_m, "<f4").reshape(-1, 3)
    bodies = np.zeros(0, RIGID_BODY) if bodies is None else bodies
    markers = np.zeros(0, LABELLED_MARKER) if markers is None else markers
    payload = b"".join((
        struct.pack("<i", frame),
        _list(len(marker_sets), sets),
        _list(len(unlabelled), unlabelled.tobytes()),
        _list(len(bodies), bodies.tobytes()),
        _list(0, b""),  # skeletons
        _list(0, b""),  # assets (NatNet 4.1)
        _list(len(markers), markers.tobytes()),
        _list(0, b""),  # force plates
        _list(0, b""),  # devices
        _SUFFIX.pack(0, 0, float(timestamp), mid_exposure, received, transmit, 0, 0,
                     FRAME_MODELS_CHANGED if models_changed else 0, 0),
    ))
    return bytearray(message(NAT_FRAMEOFDATA, payload))


def stamp_transmit(packet: bytearray, ticks: int) -> None:
    """Set the transmit stamp of a :func:`frame_of_data` packet to ``ticks``."""
    struct.pack_into("<Q", packet, len(packet) - TRANSMIT_FROM_END, ticks)


def frame_stamps(packet: bytes) -> tuple[int, int, int, int]:
    """(frame number, mid-exposure, data received, transmit) of a frame packet: what a
    client reads to compute the latency."""
    kind, payload = parse_header(packet)
    if kind != NAT_FRAMEOFDATA:
        raise PacketError(f"message {kind} is not a frame of data")
    frame, = struct.unpack_from("<i", payload)
    mid, received, transmit = struct.unpack_from("<QQQ", packet,
                                                 len(packet) - TRANSMIT_FROM_END - 16)
    return frame, mid, received, transmit


def response(value: int | str) -> bytes:
    """A ``NAT_RESPONSE`` to a command: an int32 result or a string."""
    if isinstance(value, str):
        return message(NAT_RESPONSE, _name(value))
    return message(NAT_RESPONSE, struct.pack("<i", value))


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotation matrices of (B, 4) unit quaternions x, y, z, w."""
    x, y, z, w = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


class FrameEncoder:
    """Turns OpenMoCap's frames (named markers, body poses) into NatNet frame packets.

    The model: a marker set ``all`` of the named markers (not the tracker's ``M###``), in
    the order they first appeared, one marker set per body (its markers in its layout's
    order) and the bodies. ``m_per_unit`` converts the markers' units to metres (0.001
    for mm); poses are in mm (:class:`~openmocap.bodies.model.BodyPoses`).
    ``solver_markers`` names what a body solver's ``assigned`` indexes (its
    ``marker_names``): a marker assigned to a body is sent as that body's marker (model
    id = the body's id, marker id = its row + 1), the others with model id 0 and marker id
    = their column + 1, flagged unlabelled when unnamed. A marker set's marker not seen is
    sent where its body's pose puts it, or at 0, 0, 0 when the body is not tracked.
    """

    def __init__(self, bodies: Sequence[RigidBody] = (), m_per_unit: float = 0.001,
                 solver_markers: Sequence[str] | None = None) -> None:
        from openmocap.labels.names import is_unnamed

        self._is_unnamed = is_unnamed
        self.bodies = tuple(bodies)
        self.m_per_unit = float(m_per_unit)
        owner = {m: (b, j) for b, body in enumerate(self.bodies)
                 for j, m in enumerate(body.markers)}
        solver_markers = list(solver_markers if solver_markers is not None else owner)
        # per solver marker: its body (index) and row, -1 when it is no body's
        self._solver_body = np.array([owner.get(m, (-1, -1))[0] for m in solver_markers]
                                     + [-1], np.int64)
        self._solver_row = np.array([owner.get(m, (-1, -1))[1] for m in solver_markers]
                                    + [-1], np.int64)
        self._body_ids = np.array([b.id for b in self.bodies] + [0], np.int64)
        self._layouts_m = [(b.layout - b.pivot) / 1000.0 for b in self.bodies]
        self.names: list[str] = []
        self._unnamed = np.zeros(0, bool)
        self._named: list[int] = []  # columns of the "all" set, in order
        self._named_columns = np.zeros(0, np.int64)
        self.model = Model((("all", ()),) + tuple((b.name, b.markers) for b in self.bodies),
                           self.bodies)
        self.changed = False
        """The model changed since the last packet (new named markers)."""

    def declare(self, names: Sequence[str]) -> None:
        """Tell the model every marker name now (a take's), rather than as they appear."""
        self._grow(list(names))
        self.changed = False

    def _grow(self, names: list[str]) -> None:
        new = names[len(self.names):]
        if not new:
            return
        start = len(self.names)
        self.names = list(names)
        flags = np.array([self._is_unnamed(n) for n in new], bool)
        self._unnamed = np.concatenate([self._unnamed, flags])
        added = [start + k for k in np.flatnonzero(~flags).tolist()]
        if added:
            self._named += added
            self._named_columns = np.array(self._named, np.int64)
            self.model = Model(((("all", tuple(self.names[k] for k in self._named)),)
                                + self.model.marker_sets[1:]), self.bodies)
            self.changed = True

    def encode(self, frame: int, names: list[str], xyz: np.ndarray, *,
               poses=None, assigned: np.ndarray | None = None,  # noqa: ANN001 - BodyPoses
               timestamp: float = 0.0, mid_exposure: int = 0, received: int = 0
               ) -> bytearray:
        """The packet of frame ``frame``: ``xyz`` (M, 3) in the markers' units, NaN when
        missing; ``poses`` a BodyPoses of :attr:`bodies` (None: none tracked);
        ``assigned`` (M,) the solver's marker index of each marker or -1."""
        self._grow(list(names))
        xyz_m = np.asarray(xyz, np.float64).reshape(-1, 3) * self.m_per_unit
        m = len(xyz_m)
        seen = np.isfinite(xyz_m).all(axis=1)
        unnamed = self._unnamed[:m]
        if assigned is None or len(self.bodies) == 0:
            which = np.full(m, -1, np.int64)
        else:
            which = np.asarray(assigned, np.int64)[:m]
        body = self._solver_body[which]
        row = self._solver_row[which]
        in_body = (body >= 0) & seen
        columns = np.arange(m)
        ids = np.where(in_body, (self._body_ids[body] << 16) | (row + 1), columns + 1)
        params = np.where(in_body, MARKER_HAS_MODEL | MARKER_POINT_CLOUD_SOLVED,
                          np.where(unnamed, MARKER_UNLABELLED, MARKER_POINT_CLOUD_SOLVED))
        markers = labelled_markers(ids[seen].astype(np.uint32), xyz_m[seen],
                                   params[seen].astype(np.uint16))
        unlabelled = xyz_m[seen & unnamed & ~in_body]
        named = self._named_columns
        all_set = np.zeros((len(named), 3))
        here = named < m
        all_set[here] = np.where(seen[named[here], None], xyz_m[named[here]], 0.0)
        sets = [("all", all_set)]
        records = None
        if self.bodies:
            if poses is None:
                tracked = np.zeros(len(self.bodies), bool)
                position = np.zeros((len(self.bodies), 3))
                quaternion = np.tile([0.0, 0.0, 0.0, 1.0], (len(self.bodies), 1))
                residual = np.zeros(len(self.bodies))
            else:  # untracked rows (NaN) are not read: rigid_bodies copies tracked ones
                tracked = np.asarray(poses.tracked, bool)
                position = np.asarray(poses.position, np.float64) / 1000.0
                quaternion = np.asarray(poses.quaternion, np.float64)
                residual = np.asarray(poses.residual, np.float64) / 1000.0
            records = rigid_bodies(self._body_ids[:-1], position, quaternion, residual, tracked)
            rotations = quaternion_matrices(np.where(tracked[:, None], quaternion,
                                                     [0.0, 0.0, 0.0, 1.0]))
            for b, layout in enumerate(self._layouts_m):
                placed = layout @ rotations[b].T + position[b] if tracked[b] else \
                    np.zeros_like(layout)
                mine = np.flatnonzero(in_body & (body == b))
                placed[row[mine]] = xyz_m[mine]
                sets.append((self.bodies[b].name, placed))
        changed, self.changed = self.changed, False
        return frame_of_data(frame, marker_sets=sets, unlabelled_m=unlabelled, bodies=records,
                             markers=markers, timestamp=timestamp, mid_exposure=mid_exposure,
                             received=received, models_changed=changed)
