"""Writes a rosbag2 bag (MCAP storage, CDR messages) from the frames of a
NEWTON recording, with the `rosbags` library, as a ROS 2 RGB-D driver and
`ros2 bag record` would: colour, depth registered to colour and stamped a
few milliseconds later, camera_info, and the camera pose on /tf through
map -> odom (static) -> base_link (moving) -> camera_color_optical_frame
(static). Used by tests/ros2.rs.

    write_rosbag.py RECORDING.mcap OUT_DIR [--max-frames N] [--color-encoding rgb8|bgr8]
                    [--compressed] [--splits K] [--depth-offset-ms MS]

--compressed writes colour as sensor_msgs/CompressedImage (jpeg) and depth
as image_transport's compressedDepth (16UC1, png). --splits K writes K
split files, as `ros2 bag record --max-bag-size` does. --corrupt makes
colour message 3 bad (`truncate`: its CDR cut in half; `step`: a step
shorter than a row; `encoding`: yuv422) or leaves camera_info out
(`no-info`), for the error tests. Prints one JSON line:
the frames written and each frame's ground-truth pose (TUM order).
"""
import argparse
import io
import json
import shutil
import struct
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image as PilImage
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML


def depth_metres(m):
    """A NEWTON RgbdFrame's z-depth in metres (f32), from either depth plane."""
    if len(m.depth_u16):
        units = np.frombuffer(m.depth_u16, dtype="<u2").astype(np.float64)
        return (units * m.depth_scale).astype("<f4")
    return np.frombuffer(m.depth, dtype="<f4")

TS = get_typestore(Stores.ROS2_HUMBLE)
Time = TS.types["builtin_interfaces/msg/Time"]
Header = TS.types["std_msgs/msg/Header"]
Image = TS.types["sensor_msgs/msg/Image"]
CompressedImage = TS.types["sensor_msgs/msg/CompressedImage"]
CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
RegionOfInterest = TS.types["sensor_msgs/msg/RegionOfInterest"]
TFMessage = TS.types["tf2_msgs/msg/TFMessage"]
TransformStamped = TS.types["geometry_msgs/msg/TransformStamped"]
Transform = TS.types["geometry_msgs/msg/Transform"]
Vector3 = TS.types["geometry_msgs/msg/Vector3"]
Quaternion = TS.types["geometry_msgs/msg/Quaternion"]

CAMERA_FRAME = "camera_color_optical_frame"
# Fixed transforms (parent_from_child, TUM order tx ty tz qx qy qz qw).
MAP_FROM_ODOM = (0.5, -0.25, 0.1, 0.0, 0.0, np.sin(0.15), np.cos(0.15))
BASE_FROM_CAMERA = (0.1, 0.0, 1.2, -0.5, 0.5, -0.5, 0.5)


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def qrot(q, v):
    p = np.array([v[0], v[1], v[2], 0.0])
    qc = np.array([-q[0], -q[1], -q[2], q[3]])
    return qmul(qmul(q, p), qc)[:3]


def compose(a, b):
    """(a_from_b) * (b_from_c), poses as (t, q)."""
    return (a[0] + qrot(a[1], b[0]), qmul(a[1], b[1]))


def inverse(a):
    qc = np.array([-a[1][0], -a[1][1], -a[1][2], a[1][3]])
    return (-qrot(qc, a[0]), qc)


def pose(tum):
    q = np.array(tum[3:7], dtype=float)
    return (np.array(tum[:3], dtype=float), q / np.linalg.norm(q))


def stamp(ns):
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def tf(ns, parent, child, p):
    t, q = p
    return TransformStamped(
        header=Header(stamp=stamp(ns), frame_id=parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        ),
    )


def frames(path, max_frames):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, m in reader.iter_decoded_messages():
            if channel.topic.endswith("/ingest/frames"):
                yield m
                max_frames -= 1
                if max_frames == 0:
                    return


def png(array):
    buf = io.BytesIO()
    PilImage.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("recording")
    ap.add_argument("out")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--color-encoding", default="rgb8", choices=["rgb8", "bgr8"])
    ap.add_argument("--compressed", action="store_true")
    ap.add_argument("--splits", type=int, default=1)
    ap.add_argument("--depth-offset-ms", type=float, default=3.0)
    ap.add_argument("--corrupt", choices=["truncate", "step", "encoding", "no-info"])
    a = ap.parse_args()

    msgs = list(frames(a.recording, a.max_frames))
    out = Path(a.out)
    per_split = -(-len(msgs) // a.splits)
    parts = [out if k == 0 else out.with_name(f"{out.name}.part{k}") for k in range(a.splits)]
    gts = []
    map_from_odom = pose(MAP_FROM_ODOM)
    base_from_camera = pose(BASE_FROM_CAMERA)
    for k, part in enumerate(parts):
        chunk = msgs[k * per_split:(k + 1) * per_split]
        with Writer(part, version=8, storage_plugin=StoragePlugin.MCAP) as w:
            if a.compressed:
                color = w.add_connection("/camera/color/image_raw/compressed", CompressedImage.__msgtype__, typestore=TS)
                depth = w.add_connection(
                    "/camera/aligned_depth_to_color/image_raw/compressedDepth", CompressedImage.__msgtype__, typestore=TS)
            else:
                color = w.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=TS)
                depth = w.add_connection("/camera/aligned_depth_to_color/image_raw", Image.__msgtype__, typestore=TS)
            info = w.add_connection("/camera/color/camera_info", CameraInfo.__msgtype__, typestore=TS)
            tf_topic = w.add_connection("/tf", TFMessage.__msgtype__, typestore=TS)
            tf_static = w.add_connection("/tf_static", TFMessage.__msgtype__, typestore=TS)
            first = chunk[0].header.stamp_ns
            statics = TFMessage(transforms=[
                tf(first, "map", "odom", map_from_odom),
                tf(first, "base_link", CAMERA_FRAME, base_from_camera),
            ])
            w.write(tf_static, first, TS.serialize_cdr(statics, TFMessage.__msgtype__))
            for i, m in enumerate(chunk):
                bad = a.corrupt if k * per_split + i == 3 else None
                ns = m.header.stamp_ns
                dns = ns + int(a.depth_offset_ms * 1e6)
                cam = m.camera
                wd, ht = cam.width, cam.height
                rgb = np.frombuffer(m.rgb, dtype=np.uint8).reshape(ht, wd, 3)
                metres = depth_metres(m).reshape(ht, wd)
                mm = np.round(metres.astype(np.float64) * 1000.0).astype(np.uint16)
                h = Header(stamp=stamp(ns), frame_id=CAMERA_FRAME)
                dh = Header(stamp=stamp(dns), frame_id=CAMERA_FRAME)
                if a.compressed:
                    buf = io.BytesIO()
                    PilImage.fromarray(rgb).save(buf, format="JPEG", quality=95)
                    cmsg = CompressedImage(header=h, format="rgb8; jpeg compressed bgr8", data=np.frombuffer(buf.getvalue(), dtype=np.uint8))
                    # compressedDepth: int32 format, float depthQuantA, depthQuantB, then the PNG.
                    body = struct.pack("<iff", 0, 0.0, 0.0) + png(mm)
                    dmsg = CompressedImage(header=dh, format="16UC1; compressedDepth png", data=np.frombuffer(body, dtype=np.uint8))
                    ctype = dtype = CompressedImage.__msgtype__
                else:
                    pixels = rgb[:, :, ::-1] if a.color_encoding == "bgr8" else rgb
                    # Rows padded by 4 bytes, as some drivers do: step must be honoured.
                    padded = np.zeros((ht, wd * 3 + 4), dtype=np.uint8)
                    padded[:, : wd * 3] = pixels.reshape(ht, wd * 3)
                    step = wd * 3 - 1 if bad == "step" else wd * 3 + 4
                    encoding = "yuv422" if bad == "encoding" else a.color_encoding
                    cmsg = Image(header=h, height=ht, width=wd, encoding=encoding, is_bigendian=0,
                                 step=step, data=padded.reshape(-1))
                    dmsg = Image(header=dh, height=ht, width=wd, encoding="16UC1", is_bigendian=0, step=wd * 2,
                                 data=np.frombuffer(mm.astype("<u2").tobytes(), dtype=np.uint8))
                    ctype = dtype = Image.__msgtype__
                k_matrix = np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], dtype=np.float64)
                p_matrix = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], dtype=np.float64)
                imsg = CameraInfo(header=h, height=ht, width=wd, distortion_model="plumb_bob", d=np.zeros(5),
                                  k=k_matrix, r=np.eye(3).reshape(-1), p=p_matrix, binning_x=0, binning_y=0,
                                  roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
                g = m.gt_pose
                world_from_camera = pose((g.tx, g.ty, g.tz, g.qx, g.qy, g.qz, g.qw))
                odom_from_base = compose(compose(inverse(map_from_odom), world_from_camera), inverse(base_from_camera))
                w.write(tf_topic, ns, TS.serialize_cdr(TFMessage(transforms=[tf(ns, "odom", "base_link", odom_from_base)]), TFMessage.__msgtype__))
                cdr = TS.serialize_cdr(cmsg, ctype)
                w.write(color, ns, cdr[: len(cdr) // 2] if bad == "truncate" else cdr)
                if a.corrupt != "no-info":
                    w.write(info, ns, TS.serialize_cdr(imsg, CameraInfo.__msgtype__))
                w.write(depth, dns, TS.serialize_cdr(dmsg, dtype))
                gts.append([g.tx, g.ty, g.tz, g.qx, g.qy, g.qz, g.qw])
    if a.splits > 1:
        # One bag of several splits, as `ros2 bag record --max-bag-size` leaves it.
        yaml = YAML(typ="safe")
        meta_path = out / "metadata.yaml"
        meta = yaml.load(meta_path.read_text())
        info = meta["rosbag2_bagfile_information"]
        for k, part in enumerate(parts[1:], start=1):
            for f in sorted(part.glob("*.mcap")):
                name = f"{out.name}_{k}.mcap"
                shutil.move(str(f), out / name)
                info["relative_file_paths"].append(name)
            shutil.rmtree(part)
        with meta_path.open("w") as f:
            yaml.dump(meta, f)
    print(json.dumps({"frames": len(gts), "gt": gts}))


if __name__ == "__main__":
    main()
