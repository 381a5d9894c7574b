"""ROS message conversions and parameter declarations shared by the graph's nodes.

Imports message types only (no rclpy): the agent node, the sim node, the comms relay and the tests
use the same conversions, so both ends of every topic agree on one encoding.

Camera image (topic camera/image_raw, sensor_msgs/Image): ``P x P`` pixels (57 x 57), encoding
``32FC1``, little-endian, ``step = 4 P``; each pixel is the classifier's likelihood P(z | target) in
[0, 1], 0.5 = no information (docs/conventions.md); row 0 is the south edge of the footprint, laid
out like the map grid. Header: the exposure time (the sim's step time) and frame ``uavN/camera``.

Maps (OccupancyGrid): P(target) in percent (0..100), the map grid's row-major layout, origin at the
area's south-west corner in frame ``map``.
"""
from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseStamped
from nav_msgs.msg import OccupancyGrid
from rcl_interfaces.msg import ParameterDescriptor
from sensor_msgs.msg import CameraInfo, Image
from uav_ipp_msgs.msg import CommsPacket, MeasurementPatch

from .mission import MissionConfig, load_mission
from .packets import RELAY_SENDER_ID, CellPatch, TeamPacket
from .rejections import REJECTED_PACKETS, Rejected

IMAGE_ENCODING = '32FC1'
MAP_FRAME = 'map'


# ---- parameters ---------------------------------------------------------------------------------

def declare_parameters(node, specs) -> dict:
    """Declare node parameters from (name, default, description) triples; returns name -> value."""
    values = {}
    for name, default, description in specs:
        descriptor = ParameterDescriptor(name=name, description=description)
        values[name] = node.declare_parameter(name, default, descriptor).value
    return values


def declare_mission(node) -> MissionConfig:
    """Declare every ``mission.*`` parameter (defaults: MissionConfig()) and build the validated
    mission from the node's values (a --params-file with the mission YAML sets them).

    Mission parameters take any type on the ROS side; `load_mission` checks them and raises
    MissionConfigError naming the key."""
    defaults = MissionConfig().to_flat_dict()
    flat = {}
    for name, default in defaults.items():
        descriptor = ParameterDescriptor(
            name=name, dynamic_typing=True,
            description=f'mission field {name[len("mission."):]} (uav_ipp_agent.mission.MissionConfig)')
        value = node.declare_parameter(name, default, descriptor).value
        if value is not None:  # an empty YAML list arrives as "not set"
            flat[name] = list(value) if isinstance(value, (list, tuple, array.array)) else value
    return load_mission(flat)


# ---- time -------------------------------------------------------------------------------------

def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_msg(ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


# ---- camera and poses -----------------------------------------------------------------------------

def image_bytes(likelihood: np.ndarray) -> bytes:
    """The data of the Image `image_msg` makes of a likelihood (what the lock-step sim attests)."""
    return np.ascontiguousarray(likelihood, dtype='<f4').tobytes()


def image_msg(likelihood: np.ndarray, stamp: Time, frame_id: str) -> Image:
    """A (P, P) likelihood image as sensor_msgs/Image 32FC1 (module doc)."""
    rows, cols = np.shape(likelihood)
    msg = Image(height=rows, width=cols, encoding=IMAGE_ENCODING, is_bigendian=0, step=4 * cols)
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.data = image_bytes(likelihood)
    return msg


def camera_info_msg(config: MissionConfig, stamp: Time, frame_id: str) -> CameraInfo:
    """Pinhole intrinsics of the mission's square nadir camera (no distortion)."""
    p = config.camera.pixels
    f = (p / 2.0) / math.tan(math.radians(config.camera.fov_deg) / 2.0)
    c = p / 2.0
    msg = CameraInfo(height=p, width=p, distortion_model='plumb_bob', d=[0.0] * 5,
                     k=[f, 0.0, c, 0.0, f, c, 0.0, 0.0, 1.0],
                     r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                     p=[f, 0.0, c, 0.0, 0.0, f, c, 0.0, 0.0, 0.0, 1.0, 0.0])
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def pose(position) -> Pose:
    """Pose at a metric position (3,), identity orientation."""
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in position)
    msg.orientation.w = 1.0
    return msg


def pose_stamped(position, stamp: Time, frame_id: str = MAP_FRAME) -> PoseStamped:
    msg = PoseStamped(pose=pose(position))
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def position_of(pose_msg: Pose) -> np.ndarray:
    """(3,) float64 position of a geometry_msgs/Pose."""
    p = pose_msg.position
    return np.array([p.x, p.y, p.z], dtype=np.float64)


# ---- maps ---------------------------------------------------------------------------------------

def occupancy_grid(probability: np.ndarray, config: MissionConfig, stamp: Time,
                   frame_id: str = MAP_FRAME) -> OccupancyGrid:
    """P(target) (H, W) in [0, 1] as an OccupancyGrid in percent (module doc)."""
    msg = OccupancyGrid()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.info.map_load_time = stamp
    msg.info.resolution = float(config.cell_size)
    msg.info.height, msg.info.width = probability.shape
    msg.info.origin.orientation.w = 1.0
    percent = np.rint(np.clip(probability, 0.0, 1.0) * 100.0).astype(np.int8)
    msg.data = array.array('b', percent.tobytes())
    return msg


# ---- radio packets --------------------------------------------------------------------------------

def packet_msg(packet: TeamPacket, stamp: Time) -> CommsPacket:
    """TeamPacket -> uav_ipp_msgs/CommsPacket."""
    msg = CommsPacket(sender_id=packet.sender, sequence=packet.sequence, mission_step=packet.step,
                      sender_pose=pose(packet.position), remaining_budget=max(int(packet.remaining), 0))
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    msg.patches = [MeasurementPatch(origin_row=p.row0, origin_col=p.col0, rows=p.codes.shape[0],
                                    cols=p.codes.shape[1], scale=float(p.scale),
                                    data=array.array('b', p.codes.tobytes()))
                   for p in packet.patches]
    return msg


def marker_msg(step: int, stamp: Time) -> CommsPacket:
    """The relay's round-end marker for `step` (sender RELAY_SENDER_ID, no patches)."""
    msg = CommsPacket(sender_id=RELAY_SENDER_ID, sequence=int(step), mission_step=int(step))
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    msg.sender_pose.orientation.w = 1.0
    return msg


def packet_from_msg(msg: CommsPacket) -> TeamPacket:
    """uav_ipp_msgs/CommsPacket -> TeamPacket; Rejected when a patch's data does not fill rows x cols."""
    patches = []
    for k, p in enumerate(msg.patches):
        if len(p.data) != p.rows * p.cols:
            raise Rejected(REJECTED_PACKETS, f'malformed packet from {msg.sender_id}: patch {k} has '
                                             f'{len(p.data)} values for {p.rows}x{p.cols} cells')
        codes = np.frombuffer(p.data, dtype=np.int8).reshape(p.rows, p.cols)
        patches.append(CellPatch(int(p.origin_row), int(p.origin_col), codes, float(p.scale)))
    return TeamPacket(int(msg.sender_id), int(msg.sequence), int(msg.mission_step), position_of(msg.sender_pose),
                      int(msg.remaining_budget), tuple(patches))
