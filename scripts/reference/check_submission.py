#!/usr/bin/env python3
"""Parse `ogd predict`'s submission.binproto with Python's protobuf, from the WOD-E2E challenge schema
(E2EDChallengeSubmission, the official field numbers: ../shared/specs/waymo-e2e.md), and check it
against predictions.jsonl: every frame once, 20 float32 waypoints each equal to the JSON values rounded
to float32, and the submission's header fields. Exit 1 on any difference.

    python3 scripts/reference/check_submission.py PRED_DIR [--method-name NAME]

The schema is built as a descriptor here (no protoc on the machines): the messages and field numbers of
waymo_open_dataset/protos/end_to_end_driving_submission.proto.
"""
import argparse
import json
import pathlib
import struct
import sys

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

F = descriptor_pb2.FieldDescriptorProto


def schema():
    fd = descriptor_pb2.FileDescriptorProto(name="e2ed_submission.proto", package="waymo.open_dataset", syntax="proto2")

    def msg(name, fields):
        m = fd.message_type.add(name=name)
        for number, fname, ftype, label, type_name, packed in fields:
            f = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = type_name
            if packed:
                f.options.packed = True
        return m

    rep, opt = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    msg("TrajectoryPrediction", [(1, "pos_x", F.TYPE_FLOAT, rep, None, True), (2, "pos_y", F.TYPE_FLOAT, rep, None, True)])
    msg("FrameTrajectoryPredictions", [(1, "frame_name", F.TYPE_STRING, opt, None, False),
                                       (2, "trajectory", F.TYPE_MESSAGE, opt, ".waymo.open_dataset.TrajectoryPrediction", False)])
    sub = msg("E2EDChallengeSubmission", [
        (1, "predictions", F.TYPE_MESSAGE, rep, ".waymo.open_dataset.FrameTrajectoryPredictions", False),
        (2, "submission_type", F.TYPE_ENUM, opt, ".waymo.open_dataset.E2EDChallengeSubmission.SubmissionType", False),
        (3, "account_name", F.TYPE_STRING, opt, None, False),
        (4, "unique_method_name", F.TYPE_STRING, opt, None, False),
        (5, "authors", F.TYPE_STRING, rep, None, False),
        (6, "affiliation", F.TYPE_STRING, opt, None, False),
        (7, "description", F.TYPE_STRING, opt, None, False),
        (8, "method_link", F.TYPE_STRING, opt, None, False),
        (11, "uses_public_model_pretraining", F.TYPE_BOOL, opt, None, False),
        (12, "num_model_parameters", F.TYPE_STRING, opt, None, False),
        (13, "public_model_names", F.TYPE_STRING, rep, None, False),
    ])
    e = sub.enum_type.add(name="SubmissionType")
    e.value.add(name="UNKNOWN", number=0)
    e.value.add(name="E2ED_SUBMISSION", number=1)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("waymo.open_dataset.E2EDChallengeSubmission"))


def f32(x):
    return struct.unpack("f", struct.pack("f", x))[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--method-name")
    a = ap.parse_args()
    d = pathlib.Path(a.dir)
    sub = schema()()
    sub.ParseFromString((d / "submission.binproto").read_bytes())
    preds = [json.loads(l) for l in (d / "predictions.jsonl").read_text().splitlines()]
    want = {p["frame"]: p["waypoints"] for p in preds}
    got = {}
    for p in sub.predictions:
        if p.frame_name in got:
            sys.exit(f"frame {p.frame_name} appears twice")
        got[p.frame_name] = (list(p.trajectory.pos_x), list(p.trajectory.pos_y))
    if set(got) != set(want):
        sys.exit(f"frames differ: {sorted(set(got) ^ set(want))[:5]}")
    worst = 0
    for name, w in want.items():
        xs, ys = got[name]
        if len(xs) != 20 or len(ys) != 20:
            sys.exit(f"{name}: {len(xs)} x and {len(ys)} y values, expected 20")
        for k in range(20):
            for v, ref in ((xs[k], w[k][0]), (ys[k], w[k][1])):
                if v != f32(ref):
                    worst += 1
    if worst:
        sys.exit(f"{worst} waypoint values differ from predictions.jsonl rounded to float32")
    if sub.submission_type != 1:
        sys.exit(f"submission_type {sub.submission_type}, expected E2ED_SUBMISSION (1)")
    if a.method_name is not None and sub.unique_method_name != a.method_name:
        sys.exit(f"unique_method_name {sub.unique_method_name!r}, expected {a.method_name!r}")
    print(f"submission parses with protobuf {__import__('google.protobuf').protobuf.__version__}: {len(got)} frames, "
          f"20 waypoints each equal to predictions.jsonl in float32; method {sub.unique_method_name!r}, "
          f"{sub.num_model_parameters} parameters, public models {list(sub.public_model_names)}")


if __name__ == "__main__":
    main()
