"""ROS 1 ``.bag`` and ROS 2 bags (sqlite3 ``.db3``, ``.mcap``) read without ROS via ``rosbags``.

Images come from one ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` topic. Headings
come from ``sensor_msgs/Imu`` orientation, ``sensor_msgs/MagneticField``, ``nav_msgs/Odometry``
or ``geometry_msgs/PoseStamped`` (REP-103 frames, converted with :mod:`alvimg.logs.headings`:
heading = 90 deg - yaw); positions from Odometry or PoseStamped (ENU x, y, z are alvimg's x, y,
z). Every message is timed by its ``header.stamp``, or by its bag time when the stamp is zero.

The bag is read twice: once for the (small) heading and position messages, then once for the
images, each decoded and written only when the subsampling keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.dataset import DatasetMeta
from alvimg.errors import AlvimgError
from alvimg.logs.common import (
    Frame,
    ImportSettings,
    TopicInfo,
    Track,
    write_bytes,
    write_frames,
    write_png,
)
from alvimg.logs.headings import (
    compass_from_magnetic,
    compass_from_quaternion,
    quaternion_from_compass,
)
from alvimg.utils import logger
from alvimg.validate import DEGREES, Number, check_numbers, number_rules

BAG_SUFFIXES = (".bag", ".db3", ".mcap")

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMU = "sensor_msgs/msg/Imu"
MAGNETIC = "sensor_msgs/msg/MagneticField"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"

IMAGE_TYPES = (IMAGE, COMPRESSED)
POSITION_TYPES = (ODOMETRY, POSE, POSE_COV)
HEADING_TYPES = (IMU, MAGNETIC, *POSITION_TYPES)
HEADING_SOURCE = {
    IMU: "imu",
    MAGNETIC: "magnetometer",
    ODOMETRY: "odometry",
    POSE: "pose",
    POSE_COV: "pose",
}

# Raw image encodings: (dtype, channels, OpenCV conversion to BGR/BGRA order or None).
ENCODINGS = {
    "bgr8": (np.uint8, 3, None),
    "8UC3": (np.uint8, 3, None),
    "rgb8": (np.uint8, 3, "COLOR_RGB2BGR"),
    "bgra8": (np.uint8, 4, None),
    "8UC4": (np.uint8, 4, None),
    "rgba8": (np.uint8, 4, "COLOR_RGBA2BGRA"),
    "mono8": (np.uint8, 1, None),
    "8UC1": (np.uint8, 1, None),
    "mono16": (np.uint16, 1, None),
    "16UC1": (np.uint16, 1, None),
    "bgr16": (np.uint16, 3, None),
    "16UC3": (np.uint16, 3, None),
    "rgb16": (np.uint16, 3, "COLOR_RGB2BGR"),
}


def _encoded_format(data: bytes) -> str | None:
    """``"jpeg"`` or ``"png"`` from an encoded image's magic bytes; None for anything else."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


def is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (
        path.is_dir() and (path / "metadata.yaml").is_file()
    )


def _role(msgtype: str) -> str:
    if msgtype in IMAGE_TYPES:
        return "image"
    if msgtype in POSITION_TYPES:
        return "heading+position"
    return "heading" if msgtype in HEADING_TYPES else ""


class _Bag:
    """An open bag: ``rosbags``' AnyReader with the errors turned into AlvimgError."""

    def __init__(self, path: Path) -> None:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise AlvimgError(
                f"{path}: reading ROS bags needs the 'rosbags' package: pip install 'alvimg[ros]'"
            ) from None
        self.path = path
        # Older ROS 2 bags carry no message definitions; the Humble store fills them in.
        self._reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    def __enter__(self):
        try:
            self._reader.open()
        except Exception as exc:  # rosbags raises its own error types per format
            raise AlvimgError(f"{self.path}: cannot read as a ROS bag ({exc})") from None
        return self

    def __exit__(self, *exc) -> None:
        self._reader.close()

    def topics(self) -> list[TopicInfo]:
        return [
            TopicInfo(name, info.msgtype or "", int(info.msgcount or 0), _role(info.msgtype or ""))
            for name, info in sorted(self._reader.topics.items())
        ]

    def messages(self, topics: list[str]):
        """``(topic, msgtype, time_s, msg)`` in bag order; time is the header stamp if set."""
        conns = [c for c in self._reader.connections if c.topic in topics]
        for conn, bag_time_ns, raw in self._reader.messages(connections=conns):
            msg = self._reader.deserialize(raw, conn.msgtype)
            stamp = getattr(getattr(msg, "header", None), "stamp", None)
            t_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) if stamp else 0
            yield conn.topic, conn.msgtype, (t_ns or bag_time_ns) * 1e-9, msg


def list_bag_topics(path: Path) -> list[TopicInfo]:
    with _Bag(path) as bag:
        return bag.topics()


def _pick(
    path: Path, topics: list[TopicInfo], wanted: str | None, types, what: str, option: str
) -> TopicInfo | None | list[TopicInfo]:
    """The named topic (checked), or the candidates of the right types."""
    by_name = {t.name: t for t in topics}
    if wanted is not None:
        if wanted not in by_name:
            raise AlvimgError(
                f"{path}: no topic {wanted!r}; topics are {', '.join(by_name) or 'none'}"
            )
        if by_name[wanted].msgtype not in types:
            raise AlvimgError(
                f"{path}: {option} {wanted!r} is a {by_name[wanted].msgtype}, not one of "
                f"{', '.join(types)} ({what})"
            )
        return by_name[wanted]
    return [t for t in topics if t.msgtype in types]


def _choose_topics(path: Path, topics: list[TopicInfo], s: ImportSettings):
    """Image, heading and position topics: the named ones, or the one obvious candidate."""

    def ambiguous(cands, what, option):
        names = ", ".join(f"{c.name} ({c.msgtype})" for c in cands)
        return AlvimgError(f"{path}: several {what} topics ({names}); choose one with {option}")

    image = _pick(path, topics, s.image_topic, IMAGE_TYPES, "an image", "--image-topic")
    if isinstance(image, list):
        if not image:
            listing = ", ".join(f"{t.name} ({t.msgtype})" for t in topics) or "none"
            raise AlvimgError(
                f"{path}: no sensor_msgs/Image or CompressedImage topic; topics are {listing}"
            )
        if len(image) > 1:
            raise ambiguous(image, "image", "--image-topic")
        image = image[0]
    heading = _pick(path, topics, s.heading_topic, HEADING_TYPES, "a heading", "--heading-topic")
    position = _pick(
        path, topics, s.position_topic, POSITION_TYPES, "a position", "--position-topic"
    )
    if isinstance(position, list):
        if len(position) == 1:
            position = position[0]
        elif not isinstance(heading, list) and heading.msgtype in POSITION_TYPES:
            position = heading  # the named heading topic carries positions too
        elif position:
            raise ambiguous(position, "position", "--position-topic")
        else:
            position = None
    if isinstance(heading, list):
        if len(heading) == 1:
            heading = heading[0]
        elif position is not None:
            heading = position  # one pose stream for both keeps them consistent
        elif heading:
            raise ambiguous(heading, "heading", "--heading-topic")
        else:
            heading = None
    return image, heading, position


def _read_track(bag: _Bag, topic: TopicInfo, s: ImportSettings) -> Track:
    track = Track(f"{topic.name} ({topic.msgtype})")
    no_orientation = 0
    declination = np.deg2rad(s.declination_deg)
    for _, msgtype, t, msg in bag.messages([topic.name]):
        heading, xyz = np.nan, (np.nan, np.nan, np.nan)
        if msgtype == MAGNETIC:
            m = msg.magnetic_field
            heading = compass_from_magnetic(m.x, m.y, s.magnetometer_frame, declination)
        else:
            if msgtype == IMU:
                q = msg.orientation
                # REP-145: covariance[0] == -1 means the IMU gives no orientation.
                if msg.orientation_covariance[0] == -1:
                    q = None
            else:
                pose = msg.pose.pose if msgtype in (ODOMETRY, POSE_COV) else msg.pose
                q = pose.orientation
                p = pose.position
                xyz = (p.x, p.y, p.z)
            if q is not None and q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w > 1e-12:
                heading = compass_from_quaternion(q.x, q.y, q.z, q.w, s.forward_axis)
            else:
                no_orientation += 1
        track.add(t, float(heading), xyz)
    if no_orientation:
        logger.warning(
            "%s: %d of %d messages on %s have no orientation",
            bag.path,
            no_orientation,
            len(track),
            topic.name,
        )
    return track


def _image_frame(path: Path, topic: str, msgtype: str, t: float, index: int, msg) -> Frame:
    """A :class:`Frame` for one image message; decoding waits until the frame is written."""
    name = f"frame_{index:06d}"
    if msgtype == COMPRESSED:
        data = np.asarray(msg.data, dtype=np.uint8).tobytes()
        fmt = _encoded_format(data)
        if fmt is not None:
            return Frame(t, name, ".jpg" if fmt == "jpeg" else ".png", write_bytes(data))
        raise AlvimgError(
            f"{path}: {topic}: message {index}: CompressedImage format {msg.format!r} is "
            f"neither JPEG nor PNG"
        )
    encoding = msg.encoding
    if encoding not in ENCODINGS:
        raise AlvimgError(
            f"{path}: {topic}: image encoding {encoding!r} is not supported "
            f"(supported: {', '.join(ENCODINGS)})"
        )
    dtype, channels, conversion = ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row_bytes or data.size < h * step or h == 0 or w == 0:
        raise AlvimgError(
            f"{path}: {topic}: message {index}: {encoding} image {w}x{h} with step {step} "
            f"needs {h * max(step, row_bytes)} bytes, message has {data.size}"
        )

    def write(out: Path) -> None:
        import cv2

        rows = data[: h * step].reshape(h, step)[:, :row_bytes]
        order = ">" if msg.is_bigendian else "<"
        image = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order))
        image = image.astype(dtype, copy=False).reshape(
            (h, w, channels) if channels > 1 else (h, w)
        )
        if conversion is not None:
            image = cv2.cvtColor(image, getattr(cv2, conversion))
        write_png(image)(out)

    return Frame(t, name, ".png", write)


def import_bag(path: Path, out: Path, settings: ImportSettings, meta: DatasetMeta) -> Path:
    """Import a ROS 1 or ROS 2 bag into the dataset folder ``out``; returns ``out``."""
    with _Bag(path) as bag:
        topics = bag.topics()
        image, heading, position = _choose_topics(path, topics, settings)
        logger.info(
            "%s: images from %s, headings from %s, positions from %s",
            path,
            image.name,
            heading.name if heading else "nothing",
            position.name if position else "nothing",
        )
        if heading is None:
            logger.warning(
                "%s: no Imu, MagneticField, Odometry or PoseStamped topic: headings left empty",
                path,
            )
        tracks: dict[str, Track | None] = {"heading": None, "position": None}
        if heading is not None:
            tracks["heading"] = _read_track(bag, heading, settings)
        if position is not None:
            tracks["position"] = (
                tracks["heading"] if position == heading else _read_track(bag, position, settings)
            )
        frames = (
            _image_frame(path, topic, msgtype, t, i, msg)
            for i, (topic, msgtype, t, msg) in enumerate(bag.messages([image.name]))
        )
        provenance = dict(meta.provenance)
        provenance["topics"] = {
            "image": image.name,
            "heading": heading.name if heading else None,
            "position": position.name if position else None,
        }
        meta = DatasetMeta(
            name=meta.name,
            description=meta.description,
            heading_source=HEADING_SOURCE[heading.msgtype] if heading else "",
            provenance=provenance,
        )
        return write_frames(out, frames, tracks, settings, meta, total=image.count)


STORAGES = ("ros1", "sqlite3", "mcap")


class BagWriter:
    """Write a ROS 1 ``.bag`` or a ROS 2 bag (sqlite3 or MCAP) of images and poses.

    For tests and benchmarks with known truth, and for exporting a dataset to ROS tools.
    Headings are compass radians (alvimg's convention) and are written as REP-103
    orientations (yaw = pi/2 - heading); positions are world x (east), y (north), z (up).
    ``path`` must not exist yet (rosbags' rule).

    Examples
    --------
    >>> with BagWriter(tmp / "run.bag", "ros1") as bag:   # doctest: +SKIP
    ...     bag.image("/camera/image", 0.0, image_bgr)
    ...     bag.odometry("/odom", 0.0, (1.0, 2.0, 0.0), heading_rad=0.5)
    """

    def __init__(self, path: str | Path, storage: str = "sqlite3") -> None:
        if storage not in STORAGES:
            raise AlvimgError(f"storage={storage!r} is not one of {STORAGES}")
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise AlvimgError(
                "writing ROS bags needs 'rosbags': pip install 'alvimg[ros]'"
            ) from None
        self.path, self.storage = Path(path), storage
        if storage == "ros1":
            from rosbags.rosbag1 import Writer

            self._ts = get_typestore(Stores.ROS1_NOETIC)
            self._writer = Writer(self.path)
            self._serialize = self._ts.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
            self._ts = get_typestore(Stores.ROS2_HUMBLE)
            self._writer = Writer(self.path, version=9, storage_plugin=plugin)
            self._serialize = self._ts.serialize_cdr
        self._conns: dict[str, object] = {}
        self._seq = 0

    def __enter__(self) -> BagWriter:
        self._writer.open()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            try:
                self._writer.close()  # writes what rosbags buffered, then the index
                return
            except BaseException:
                self._abort()
                raise
        self._abort()

    def _abort(self) -> None:
        """After a failed write (a full disk): close the files without an index, so none stays
        open; the first error is the one reported."""
        try:
            self._writer.abort()
        except Exception:  # noqa: BLE001 - a second error from a broken writer
            pass

    def _T(self, name: str):
        return self._ts.types[name]

    def _header(self, t_s: float, zero_stamp: bool = False):
        t_ns = 0 if zero_stamp else int(round(t_s * 1e9))
        stamp = self._T("builtin_interfaces/msg/Time")(
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
        )
        self._seq += 1
        if self.storage == "ros1":
            return self._T("std_msgs/msg/Header")(seq=self._seq, stamp=stamp, frame_id="base")
        return self._T("std_msgs/msg/Header")(stamp=stamp, frame_id="base")

    def write(self, topic: str, msgtype: str, t_s: float, msg) -> None:
        """Write any message (built with this writer's typestore) at bag time ``t_s``."""
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self._ts)
        self._writer.write(self._conns[topic], int(round(t_s * 1e9)), self._serialize(msg, msgtype))

    def image(
        self,
        topic: str,
        t_s: float,
        image: np.ndarray,
        encoding: str = "bgr8",
        compressed: str | None = None,
        zero_stamp: bool = False,
    ) -> None:
        """An image message.

        ``image`` holds the pixels exactly as ``encoding`` lays them out (e.g. RGB order for
        ``rgb8``; (H, W) uint16 for ``mono16``). ``compressed="jpeg"`` or ``"png"`` writes a
        CompressedImage of the BGR/grey ``image`` instead. ``zero_stamp`` leaves the header
        stamp at zero (readers then fall back to the bag time).
        """
        if compressed not in (None, "jpeg", "png"):
            raise AlvimgError(f"compressed={compressed!r} must be None, 'jpeg' or 'png'")
        header = self._header(t_s, zero_stamp)
        if compressed is not None:
            import cv2

            ok, data = cv2.imencode(".jpg" if compressed == "jpeg" else ".png", image)
            if not ok:
                raise AlvimgError(f"cannot encode a {image.shape} image as {compressed}")
            return self.compressed(topic, t_s, data.tobytes(), compressed, header)
        image = np.ascontiguousarray(image)
        h, w = image.shape[:2]
        msg = self._T(IMAGE)(
            header=header,
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=image.strides[0],
            data=image.view(np.uint8).ravel(),
        )
        self.write(topic, IMAGE, t_s, msg)

    def compressed(self, topic: str, t_s: float, data: bytes, fmt: str, header=None) -> None:
        """A CompressedImage of already-encoded bytes (``fmt``: "jpeg" or "png")."""
        msg = self._T(COMPRESSED)(
            header=header or self._header(t_s), format=fmt, data=np.frombuffer(data, np.uint8)
        )
        self.write(topic, COMPRESSED, t_s, msg)

    def _pose(self, xyz, heading_rad: float):
        qx, qy, qz, qw = (float(a) for a in quaternion_from_compass(heading_rad))
        return self._T("geometry_msgs/msg/Pose")(
            position=self._T("geometry_msgs/msg/Point")(*(float(a) for a in xyz)),
            orientation=self._T("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
        )

    def odometry(self, topic: str, t_s: float, xyz, heading_rad: float) -> None:
        """A nav_msgs/Odometry of the body pose (zero twist, zero covariance)."""
        zeros36 = np.zeros(36)
        v3 = self._T("geometry_msgs/msg/Vector3")
        msg = self._T(ODOMETRY)(
            header=self._header(t_s),
            child_frame_id="base_link",
            pose=self._T("geometry_msgs/msg/PoseWithCovariance")(
                pose=self._pose(xyz, heading_rad), covariance=zeros36
            ),
            twist=self._T("geometry_msgs/msg/TwistWithCovariance")(
                twist=self._T("geometry_msgs/msg/Twist")(
                    linear=v3(0.0, 0.0, 0.0), angular=v3(0.0, 0.0, 0.0)
                ),
                covariance=zeros36,
            ),
        )
        self.write(topic, ODOMETRY, t_s, msg)

    def pose(self, topic: str, t_s: float, xyz, heading_rad: float) -> None:
        """A geometry_msgs/PoseStamped."""
        msg = self._T(POSE)(header=self._header(t_s), pose=self._pose(xyz, heading_rad))
        self.write(topic, POSE, t_s, msg)

    def imu(self, topic: str, t_s: float, heading_rad: float | None) -> None:
        """A sensor_msgs/Imu, level, with the heading's orientation (None: "no orientation")."""
        v3 = self._T("geometry_msgs/msg/Vector3")
        cov = np.zeros(9)
        pose = self._pose((0.0, 0.0, 0.0), 0.0 if heading_rad is None else heading_rad)
        if heading_rad is None:
            cov[0] = -1.0  # REP-145: orientation not provided
        msg = self._T(IMU)(
            header=self._header(t_s),
            orientation=pose.orientation,
            orientation_covariance=cov,
            angular_velocity=v3(0.0, 0.0, 0.0),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=v3(0.0, 0.0, 9.81),
            linear_acceleration_covariance=np.zeros(9),
        )
        self.write(topic, IMU, t_s, msg)

    def magnetic(self, topic: str, t_s: float, heading_rad: float, field_t: float = 2e-5) -> None:
        """A level FLU sensor_msgs/MagneticField for a compass heading (no declination)."""
        v3 = self._T("geometry_msgs/msg/Vector3")
        msg = self._T(MAGNETIC)(
            header=self._header(t_s),
            magnetic_field=v3(field_t * np.cos(heading_rad), field_t * np.sin(heading_rad), -4e-5),
            magnetic_field_covariance=np.zeros(9),
        )
        self.write(topic, MAGNETIC, t_s, msg)


@number_rules(period_s=Number(lo=0, lo_open=True, unit="seconds"))
@dataclass(frozen=True)
class ExportSettings:
    """How :func:`write_dataset_bag` (``alvimg export``) writes a dataset as a bag."""

    image_topic: str = "/camera/image"  # sensor_msgs/CompressedImage frames
    pose_topic: str = "/odom"  # nav_msgs/Odometry poses at the image stamps
    heading_column: str = "heading"  # captures.csv column of the headings (e.g. heading_true)
    period_s: float = 0.1  # seconds between frames where the dataset has no t column

    def __post_init__(self) -> None:
        for name in ("image_topic", "pose_topic"):
            topic = getattr(self, name)
            if not topic.startswith("/") or any(c.isspace() for c in topic):
                raise AlvimgError(f"{name}={topic!r} must be a ROS topic name like /camera/image")
        check_numbers(self, self.number_rules)


def write_dataset_bag(
    dataset,
    path: str | Path,
    storage: str = "sqlite3",
    image_topic: str = ExportSettings.image_topic,
    pose_topic: str = ExportSettings.pose_topic,
    heading_column: str = ExportSettings.heading_column,
    period_s: float = ExportSettings.period_s,
) -> Path:
    """Write a dataset folder as a bag: CompressedImage frames (file bytes as they are) and
    Odometry poses at the same stamps, for captures with a position and a heading.

    Stamps are the ``t`` column, or ``period_s`` apart where it is missing. JPEG and PNG
    images are copied byte for byte; others are re-encoded as PNG. ``heading_column`` may name
    an extra column (e.g. ``heading_true`` of rendered datasets).
    """

    ExportSettings(image_topic, pose_topic, heading_column, period_s)  # validates them
    path = Path(path)
    heading_deg = dataset.number_column(heading_column, DEGREES)
    z = np.nan_to_num(dataset.z)
    try:
        _write_frames(dataset, path, storage, image_topic, pose_topic, heading_deg, z, period_s)
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from exc  # rosbags' writes name none
    return path


def _write_frames(dataset, path, storage, image_topic, pose_topic, heading_deg, z, period_s):
    import cv2

    with BagWriter(path, storage) as bag:
        for i in range(len(dataset)):
            t = dataset.t[i] if np.isfinite(dataset.t[i]) else i * period_s
            data = dataset.image_path(i).read_bytes()
            fmt = _encoded_format(data)
            if fmt is None:
                fmt = "png"
                image = cv2.imread(str(dataset.image_path(i)), cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise AlvimgError(f"{dataset.image_path(i)}: OpenCV cannot read the image")
                data = cv2.imencode(".png", image)[1].tobytes()
            bag.compressed(image_topic, t, data, fmt)
            if np.isfinite([dataset.x[i], dataset.y[i], heading_deg[i]]).all():
                bag.odometry(
                    pose_topic, t, (dataset.x[i], dataset.y[i], z[i]), np.deg2rad(heading_deg[i])
                )
