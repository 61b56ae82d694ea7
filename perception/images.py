"""Camera images on the wire as Foxglove messages (DESIGN.md section 3, image mode).

``<ns>/agent/<i>/camera/<c>`` carries ``foxglove.CompressedImage`` (format "jpeg" or "png") or
``foxglove.RawImage`` (encoding "mono8"); ``<ns>/agent/<i>/camera/<c>/calibration`` a
``foxglove.CameraCalibration`` (plumb_bob). A receiver checks what it decodes against the camera it
expects (size, encoding, depth) and raises :class:`wire.codec.Malformed` otherwise.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError

from mavswarm.camera import CameraModel
from mavswarm.wire import codec
from mavswarm.wire.codec import Malformed

FORMATS = ("jpeg", "png", "raw")


def wire_format(fmt: str, shared_memory: bool) -> str:
    """The format the world sends ``[sensors] image_format`` in: "auto" is raw mono8 where its session takes
    shared memory (every receiver on its host: no encoding, no decoding, no copy through a socket), JPEG where
    not (receivers on other hosts)."""
    if fmt == "auto":
        return "raw" if shared_memory else "jpeg"
    return fmt


def message_type(fmt: str) -> type:
    return RawImage if fmt == "raw" else CompressedImage


def encode(img: np.ndarray, fmt: str, stamp_ns: int, frame_id: str, jpeg_quality: int = 90) -> CompressedImage | RawImage:
    """A mono8 image (H, W) as the Foxglove message of ``fmt`` (jpeg, png or raw: "auto" is the world's to
    resolve, ``wire_format``)."""
    if fmt not in FORMATS:
        raise ValueError(f"image format {fmt!r}: must be one of {', '.join(FORMATS)}")
    if fmt == "raw":
        msg = RawImage(frame_id=frame_id, width=img.shape[1], height=img.shape[0], encoding="mono8", step=img.shape[1],
                       data=img.tobytes())
    else:
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
        ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img, params)
        if not ok:
            raise ValueError(f"cannot encode a {img.shape} image as {fmt}")
        msg = CompressedImage(frame_id=frame_id, data=buf.tobytes(), format=fmt)
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return msg


def serialized(img: np.ndarray, fmt: str, stamp_ns: int, frame_id: str, jpeg_quality: int = 90) -> bytes:
    """``encode(...).SerializeToString()``, the same bytes; a raw image's pixels copied once (from the image into
    the bytes) instead of three times (into the message, out of it, into the bytes)."""
    if fmt != "raw":
        return encode(img, fmt, stamp_ns, frame_id, jpeg_quality).SerializeToString()
    h, w = img.shape
    return b"".join((_raw_head(w, h, stamp_ns), np.ascontiguousarray(img, np.uint8).data, _raw_tail(frame_id)))


@functools.lru_cache(maxsize=8)
def _raw_head(width: int, height: int, stamp_ns: int) -> bytes:
    """A serialized mono8 RawImage up to its pixels: fields in number order, as protobuf writes them (1-5), then
    data's tag and length (field 6); frame_id (7) follows the pixels (``_raw_tail``). Kept for the last few stamps:
    every camera of a tick has the same head."""
    head = RawImage(width=width, height=height, encoding="mono8", step=width)
    head.timestamp.FromNanoseconds(int(stamp_ns))
    return head.SerializeToString() + b"\x32" + codec.varint(width * height)


def _raw_tail(frame_id: str) -> bytes:
    return RawImage(frame_id=frame_id).SerializeToString()


class RawBuffer:
    """One camera's serialized mono8 ``foxglove.RawImage`` in a buffer of its own, used again frame after frame:
    the image is drawn straight into it (``pixels``), so that sending it costs no serializing: no new 400 kB
    bytes object a camera and frame to copy the image into (in flight ~5 % of the world's CPU in exp4; where
    such objects are fresh pages from the kernel, ~150 us more each to fault them in). ``data`` is the message,
    the bytes of ``serialized(image, "raw", stamp, frame_id)``."""

    def __init__(self, width: int, height: int, frame_id: str):
        self.width, self.height = width, height
        self.tail = _raw_tail(frame_id)
        self.data = bytearray()
        self.image: np.ndarray | None = None
        self._shows: int | None = None  # the background image the pixels hold (None: a drawn one, or nothing yet)

    def pixels(self, stamp_ns: int) -> np.ndarray:
        """The image (H, W) of the message stamped ``stamp_ns``, a view into ``data`` to draw in; what the
        previous frame left in it stays until drawn over."""
        head = _raw_head(self.width, self.height, stamp_ns)
        if self.image is None or len(head) + self.image.size + len(self.tail) != len(self.data):
            # the stamp's length changed (or the first frame): a new buffer (one a view is into cannot be resized)
            self.data = bytearray(len(head) + self.width * self.height + len(self.tail))
            self.data[len(self.data) - len(self.tail):] = self.tail
            self.image = np.frombuffer(self.data, np.uint8, self.width * self.height, len(head)).reshape(self.height, self.width)
            self._shows = None
        self.data[:len(head)] = head
        return self.image

    def message(self, shot: np.ndarray | int, backgrounds: list[np.ndarray]) -> bytearray:
        """The message of what the renderer gave this camera after ``pixels``: an image drawn in the pixels, or the
        index of one of ``backgrounds`` (a camera that sees nothing), copied in unless the pixels hold it already."""
        if isinstance(shot, int):
            if self._shows != shot:
                self.image[:] = backgrounds[shot]
            self._shows = shot
        else:
            self._shows = None
        return self.data


_DATA_KEY = (6 << 3) | 2  # RawImage.data: field 6, length-delimited


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise Malformed("RawImage: a field runs past the end")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def parse_raw(payload: bytes) -> tuple[RawImage, memoryview]:
    """A serialized ``foxglove.RawImage``: the message without its pixels (parsed by protobuf) and the pixels, a
    view into ``payload`` (not copied out of it and into a message and out again: a 400 kB image three times).
    Raises Malformed on anything protobuf would not parse."""
    pos, n, cut = 0, len(payload), None
    while pos < n:  # walk the fields to the pixels (the last data field, as protobuf keeps)
        start = pos
        key = payload[pos]  # a key of one byte (every field's of RawImage) read inline: a call a field fewer
        if key < 0x80:
            pos += 1
        else:
            key, pos = _varint(payload, pos)
        wire = key & 7
        if wire == 0:
            _, pos = _varint(payload, pos)
        elif wire == 2:
            length = payload[pos] if pos < n else 0x80
            if length < 0x80:
                pos += 1
            else:
                length, pos = _varint(payload, pos)
            if key == _DATA_KEY:
                cut = (start, pos, pos + length)
            pos += length
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        else:
            raise Malformed(f"RawImage: wire type {wire} (field {key >> 3})")
        if pos > n or key >> 3 == 0:
            raise Malformed("RawImage: a field runs past the end" if pos > n else "RawImage: field number 0")
    head = RawImage()
    try:
        head.ParseFromString(payload if cut is None else payload[:cut[0]] + payload[cut[2]:])
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise Malformed(f"cannot parse foxglove.RawImage: {exc}") from None
    return head, memoryview(payload)[cut[1]:cut[2]] if cut is not None else memoryview(b"")


def decode_raw(payload: bytes, camera: CameraModel) -> tuple[np.ndarray, int]:
    """``decode`` of a serialized ``foxglove.RawImage`` and its stamp [ns], the image a view into ``payload``."""
    head, data = parse_raw(payload)
    return _raw_image(head, data, camera), stamp_ns(head.timestamp)


def stamp_ns(ts) -> int:
    """A ``google.protobuf.Timestamp`` (an image's) in ns; raises Malformed on one out of protobuf's range (nanos
    beyond 0..999 999 999, seconds beyond the years 1..9999), which protobuf parses but will not convert."""
    try:
        return ts.ToNanoseconds()
    except ValueError as exc:
        raise Malformed(f"image stamp: {exc}") from None


def _raw_image(msg: RawImage, data, camera: CameraModel) -> np.ndarray:
    if msg.encoding != "mono8":
        raise Malformed(f"raw image encoding {msg.encoding!r}: expected mono8")
    if (msg.width, msg.height) != (camera.width, camera.height) or msg.step != msg.width:
        raise Malformed(f"raw image {msg.width} x {msg.height} (step {msg.step}): expected {camera.width} x {camera.height}")
    if len(data) != msg.width * msg.height:
        raise Malformed(f"raw image holds {len(data)} bytes for {msg.width} x {msg.height} mono8")
    return np.frombuffer(data, np.uint8).reshape(msg.height, msg.width)


def raw_to_jpeg(payload: bytes, quality: int) -> bytes | None:
    """A serialized mono8 ``foxglove.RawImage`` as a serialized JPEG ``foxglove.CompressedImage`` of the same
    stamp and frame (what a recording keeps of images that flew raw); None if it is no such image."""
    try:
        msg, data = parse_raw(payload)
    except Malformed:  # not an image
        return None
    if msg.encoding != "mono8" or msg.step != msg.width or len(data) != msg.width * msg.height or not msg.width:
        return None
    out = encode(np.frombuffer(data, np.uint8).reshape(msg.height, msg.width), "jpeg", 0, msg.frame_id, quality)
    out.timestamp.CopyFrom(msg.timestamp)
    return out.SerializeToString()


def decode(msg: CompressedImage | RawImage, camera: CameraModel) -> np.ndarray:
    """The mono8 image (H, W) in ``msg``; raises Malformed unless it is ``camera``'s size in mono8 (a BGR/RGB
    compressed image is converted to grey)."""
    if isinstance(msg, RawImage):
        return _raw_image(msg, msg.data, camera)
    if msg.format not in ("jpeg", "png"):
        raise Malformed(f"compressed image format {msg.format!r}: expected jpeg or png")
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise Malformed(f"{msg.format} data ({len(msg.data)} bytes) does not decode")
    if img.dtype != np.uint8:
        raise Malformed(f"{msg.format} image of depth {img.dtype}: expected 8 bits")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.shape != (camera.height, camera.width):
        raise Malformed(f"image {img.shape[1]} x {img.shape[0]}: expected {camera.width} x {camera.height}")
    return img


def calibration(camera: CameraModel, stamp_ns: int, frame_id: str) -> CameraCalibration:
    """``camera`` as a Foxglove CameraCalibration (plumb_bob: k1, k2, p1, p2, k3)."""
    K = camera.K
    d = np.zeros(5)
    d[: min(5, camera.dist.size)] = camera.dist[:5]
    P = np.hstack([K, np.zeros((3, 1))])
    msg = CameraCalibration(frame_id=frame_id, width=camera.width, height=camera.height, distortion_model="plumb_bob",
                            D=d.tolist(), K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return msg
