#!/usr/bin/env python3
"""A WOD-E2E TFRecord written by another implementation: Python's protobuf and a Python TFRecord writer.

The schema below is this script's own transcription of the public `waymo.open_dataset` messages ogd reads
(shared/specs/waymo-e2e.md), built at run time as a descriptor (no protoc needed), plus fields ogd does not
know (to be skipped). Python's protobuf writes repeated scalars of proto2 unpacked unless [packed=true]:
the ego states are declared packed and the camera intrinsics unpacked, as in the real schema, and one
extra message uses the opposite for both. Writes tests/fixtures/e2ed_python.tfrecord and
tests/fixtures/e2ed_python.json (the values, for the test to compare).

    pip install protobuf pillow && python3 scripts/reference/e2ed_fixture.py
"""
import json
import pathlib
import struct

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

F = descriptor_pb2.FieldDescriptorProto


def field(msg, name, number, ftype, label=F.LABEL_OPTIONAL, type_name=None, packed=None):
    f = msg.field.add(name=name, number=number, type=ftype, label=label)
    if type_name:
        f.type_name = type_name
    if packed is not None:
        f.options.packed = packed
    return f


def schema(packed_states=True, packed_intrinsic=False):
    fd = descriptor_pb2.FileDescriptorProto(name=f"e2ed_{packed_states}_{packed_intrinsic}.proto", package="t", syntax="proto2")
    tr = fd.message_type.add(name="Transform")
    field(tr, "transform", 1, F.TYPE_DOUBLE, F.LABEL_REPEATED)
    cal = fd.message_type.add(name="CameraCalibration")
    field(cal, "name", 1, F.TYPE_INT32)
    field(cal, "intrinsic", 2, F.TYPE_DOUBLE, F.LABEL_REPEATED, packed=packed_intrinsic)
    field(cal, "extrinsic", 3, F.TYPE_MESSAGE, type_name=".t.Transform")
    field(cal, "width", 4, F.TYPE_INT32)
    field(cal, "height", 5, F.TYPE_INT32)
    field(cal, "rolling_shutter_direction", 6, F.TYPE_INT32)
    ctx = fd.message_type.add(name="Context")
    field(ctx, "name", 1, F.TYPE_STRING)
    field(ctx, "camera_calibrations", 2, F.TYPE_MESSAGE, F.LABEL_REPEATED, ".t.CameraCalibration")
    field(ctx, "stats", 4, F.TYPE_BYTES)  # unused by ogd
    img = fd.message_type.add(name="CameraImage")
    field(img, "name", 1, F.TYPE_INT32)
    field(img, "image", 2, F.TYPE_BYTES)
    field(img, "pose", 3, F.TYPE_MESSAGE, type_name=".t.Transform")
    field(img, "pose_timestamp", 5, F.TYPE_DOUBLE)
    field(img, "shutter", 6, F.TYPE_DOUBLE)
    fr = fd.message_type.add(name="Frame")
    field(fr, "context", 1, F.TYPE_MESSAGE, type_name=".t.Context")
    field(fr, "timestamp_micros", 2, F.TYPE_INT64)
    field(fr, "pose", 3, F.TYPE_MESSAGE, type_name=".t.Transform")
    field(fr, "images", 4, F.TYPE_MESSAGE, F.LABEL_REPEATED, ".t.CameraImage")
    field(fr, "no_label_zone_objects", 7, F.TYPE_FIXED32, F.LABEL_REPEATED)  # stands for unused lidar/labels
    st = fd.message_type.add(name="EgoTrajectoryStates")
    for i, n in enumerate(["pos_x", "pos_y", "pos_z", "vel_x", "vel_y", "accel_x", "accel_y"], 1):
        field(st, n, i, F.TYPE_FLOAT, F.LABEL_REPEATED, packed=packed_states)
    field(st, "preference_score", 8, F.TYPE_FLOAT)
    e2e = fd.message_type.add(name="E2EDFrame")
    field(e2e, "frame", 1, F.TYPE_MESSAGE, type_name=".t.Frame")
    field(e2e, "future_states", 5, F.TYPE_MESSAGE, type_name=".t.EgoTrajectoryStates")
    field(e2e, "past_states", 6, F.TYPE_MESSAGE, type_name=".t.EgoTrajectoryStates")
    field(e2e, "intent", 7, F.TYPE_INT32)
    field(e2e, "preference_trajectories", 8, F.TYPE_MESSAGE, F.LABEL_REPEATED, ".t.EgoTrajectoryStates")
    field(e2e, "extra_sfixed64", 12, F.TYPE_SFIXED64)  # unknown to ogd: wire type 1
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("t.E2EDFrame"))


def crc32c(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def masked(data):
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tiny_jpeg(shade):
    """An 8x8 JPEG by Pillow's libjpeg: another encoder than ogd's."""
    import io
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (shade, 100, 200)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def make(cls, k, packed_note):
    m = cls()
    m.frame.context.name = f"python-frame-{k}"
    m.frame.context.stats = b"\x01\x02"
    m.frame.timestamp_micros = 1_600_000_000_000_000 + k
    m.frame.pose.transform.extend([1.0] * 16)
    m.frame.no_label_zone_objects.extend([7, 8, 9])
    # Images before calibrations and in another order: matched by name, not position.
    for cam in (3, 1):
        im = m.frame.images.add(name=cam, image=tiny_jpeg(40 * cam), pose_timestamp=0.5)
        im.pose.transform.extend([0.0] * 16)
    for cam in (1, 3):
        c = m.frame.context.camera_calibrations.add(name=cam, width=8, height=8, rolling_shutter_direction=2)
        c.intrinsic.extend([100.0 + cam, 100.0, 4.0, 4.0, 0.01, 0.0, 0.0, 0.0, 0.0])
        c.extrinsic.transform.extend([float(i) for i in range(16)])
    for i in range(16):
        t = (i - 15) * 0.25
        m.past_states.pos_x.append(5.0 * t)
        m.past_states.pos_y.append(0.1 * t * t)
        m.past_states.pos_z.append(0.0)
        m.past_states.vel_x.append(5.0)
        m.past_states.vel_y.append(0.2 * t)
        m.past_states.accel_x.append(0.0)
        m.past_states.accel_y.append(0.2)
    for i in range(20):
        m.future_states.pos_x.append(1.25 * (i + 1))
        m.future_states.pos_y.append(-0.05 * (i + 1) ** 1.5)
    m.intent = 1 + k % 3
    for r, score in enumerate([9.5, 4.0, -1.0]):
        p = m.preference_trajectories.add(preference_score=score)
        p.pos_x.extend([1.2 * (i + 1) + r for i in range(21)])
        p.pos_y.extend([0.0] * 21)
    m.extra_sfixed64 = -5
    data = m.SerializeToString()
    want = {
        "name": m.frame.context.name,
        "intent": ["UNKNOWN", "GO_STRAIGHT", "GO_LEFT", "GO_RIGHT"][m.intent],
        "past": {k2: list(getattr(m.past_states, f)) for k2, f in
                 [("x", "pos_x"), ("y", "pos_y"), ("vx", "vel_x"), ("vy", "vel_y"), ("ax", "accel_x"), ("ay", "accel_y")]},
        "future": {"x": list(m.future_states.pos_x), "y": list(m.future_states.pos_y)},
        "raters": [{"x": list(p.pos_x), "y": list(p.pos_y), "score": p.preference_score} for p in m.preference_trajectories],
        "cameras": [{"name": n, "width": 8, "height": 8} for n in ("FRONT_RIGHT", "FRONT")],
        "encoding": packed_note,
    }
    return data, want


def main():
    out = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures"
    out.mkdir(parents=True, exist_ok=True)
    records, wants = [], []
    for k, (ps, pi) in enumerate([(True, False), (False, True)]):
        data, want = make(schema(ps, pi), k, f"states packed={ps}, intrinsic packed={pi}")
        records.append(data)
        wants.append(want)
    with open(out / "e2ed_python.tfrecord", "wb") as f:
        for data in records:
            n = struct.pack("<Q", len(data))
            f.write(n + struct.pack("<I", masked(n)) + data + struct.pack("<I", masked(data)))
    (out / "e2ed_python.json").write_text(json.dumps(wants, indent=1))
    print(f"wrote {len(records)} records to {out / 'e2ed_python.tfrecord'}")


if __name__ == "__main__":
    main()
