"""External pose files: the formats, their errors, and real KITTI ground truth vs the KITTI MCAP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cvtstream.errors import PoseFileError
from cvtstream.geometry import quat_to_matrix
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.sources.pose_messages import POSE_SCHEMAS, samples_from_message
from cvtstream.sources.pose_source import Tf, Topic
from cvtstream.sources.pose_tracker import LookupStatus, PoseTracker
from tests.conftest import shared_path

S = 1_000_000_000

# KITTI odometry sequence 00 calibration: velodyne -> left camera (Tr in calib.txt)
TR_00 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
KITTI00_FRAMES = [0, 5, 15, 52, 88, 94, 95, 198, 199, 850]
KITTI_EPOCH_NS = 1317354000 * S  # the MCAPs place KITTI time 0 at this stamp


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


KITTI_ROW = "1 0 0 1.5 0 1 0 2.5 0 0 1 3.5"


# ------------------------------------------------------------------------------ formats


def test_kitti_plain_whitespace_and_comma(tmp_path: Path) -> None:
    for name, sep in (("a.txt", " "), ("b.csv", ",")):
        rows = [KITTI_ROW.replace(" ", sep), KITTI_ROW.replace("1.5", "4.0").replace(" ", sep)]
        pf = read_pose_file(write(tmp_path, name, "\n".join(rows) + "\n"))
        assert pf.format == "kitti" and pf.trajectory is None and pf.by_index is not None
        assert pf.by_index.shape == (2, 4, 4)
        np.testing.assert_array_equal(pf.by_index[0, :3, 3], [1.5, 2.5, 3.5])
        np.testing.assert_array_equal(pf.by_index[1, 3], [0, 0, 0, 1])
        assert pf.by_index[1, 0, 3] == 4.0


def test_kitti_with_times_exact_nanoseconds_and_offset(tmp_path: Path) -> None:
    p = write(tmp_path, "t.txt", f"0 {KITTI_ROW}\n5.390861 {KITTI_ROW}\n0.1037359 {KITTI_ROW}\n")
    pf = read_pose_file(p, time_offset_ns=KITTI_EPOCH_NS)
    assert pf.format == "kitti-times" and pf.trajectory is not None and pf.by_index is None
    # relative times parsed exactly, then offset
    assert pf.trajectory.stamps_ns.tolist() == [
        KITTI_EPOCH_NS,
        KITTI_EPOCH_NS + 103_735_900,
        KITTI_EPOCH_NS + 5_390_861_000,
    ]


def test_tum_with_comments(tmp_path: Path) -> None:
    q = [0.0, 0.0, math.sin(0.25), math.cos(0.25)]
    text = (
        "# timestamp tx ty tz qx qy qz qw\n\n"
        f"1317354001.5 1 2 3 {q[0]} {q[1]} {2 * q[2]} {2 * q[3]}\n"
        "# a comment in the middle\n"
        "1317354002.5 3 2 1 0 0 0 1\n"
    )
    pf = read_pose_file(write(tmp_path, "traj.tum", text))
    assert pf.format == "tum" and pf.trajectory is not None
    assert pf.trajectory.span == (1317354001_500_000_000, 1317354002_500_000_000)
    # absolute seconds: float("1317354005.390861") * 1e9 is 56 ns off; decimals are exact
    p = write(tmp_path, "abs.tum", "1317354005.390861 0 0 0 0 0 0 1\n")
    exact = read_pose_file(p).trajectory
    assert exact is not None and exact.stamps_ns.tolist() == [1317354005_390_861_000]
    first = pf.trajectory.at(1317354001_500_000_000)
    assert first is not None
    np.testing.assert_allclose(first, quat_to_matrix(q, [1, 2, 3]), atol=1e-15)


def test_csv_with_header_seconds_and_nanoseconds(tmp_path: Path) -> None:
    text = "qw,qx,qy,qz,x,y,z,timestamp,extra\n1,0,0,0,1,2,3,10.000000001,a\n1,0,0,0,2,2,3,11,b\n"
    pf = read_pose_file(write(tmp_path, "s.csv", text), time_offset_ns=5)
    assert pf.format == "csv" and pf.trajectory is not None
    assert pf.trajectory.stamps_ns.tolist() == [10 * S + 6, 11 * S + 5]
    mid = pf.trajectory.at(10 * S + 500_000_005)
    assert mid is not None and mid[0, 3] == pytest.approx(1.5, abs=1e-8)

    text = "stamp_ns tx ty tz qx qy qz qw\n1317354000123456789 1 2 3 0 0 0 1\n"
    pf = read_pose_file(write(tmp_path, "n.csv", text))
    assert pf.trajectory is not None
    assert pf.trajectory.stamps_ns.tolist() == [1317354000123456789]


def test_explicit_format_is_checked(tmp_path: Path) -> None:
    p = write(tmp_path, "k.txt", KITTI_ROW + "\n")
    with pytest.raises(PoseFileError, match=r"line 1: expected 8 values"):
        read_pose_file(p, format="tum")
    with pytest.raises(PoseFileError, match="unknown pose file format"):
        read_pose_file(p, format="g2o")
    assert read_pose_file(p, format="csv").format == "kitti"  # a headerless 12-column CSV


# ------------------------------------------------------------------------------ bad files


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (
            f"{KITTI_ROW}\n{KITTI_ROW}\n1 0 0 0 1 0 0 0 1 0 0\n",
            r"line 3: expected 12 values.*found 11",
        ),
        (f"{KITTI_ROW}\n1 0 0 1.5 0 abc 0 2 0 0 1 3\n", r"line 2: column 6 is not a number: 'abc'"),
        (f"# header\n\n{KITTI_ROW}\n1 0 0 1 0 1 0 2 0 0 nan 3\n", r"line 4: column 11"),
        ("1 2 3 4 5\n", r"line 1: cannot tell the format: 5 numbers"),
        (f"{KITTI_ROW}\n1 2 3 4 5 6 7 8 9 10 11 12\n", r"line 2: the 3x3 part is not a rotation"),
        ("1.0 1 2 3 0 0 0 0\n", r"line 1: quaternion .* zero length"),
        ("0.5x 1 2 3 0 0 0 1\n", r"line 1: column 1 is not a number: '0.5x'"),
        ("a,x,y,z,qx,qy,qz,qw\n1,1,2,3,0,0,0,1\n", r"line 1: header row names no time column"),
        (
            "t,x,y,z,qx,qy,qz\n1,1,2,3,0,0,0\n",
            r"line 1: header row lacks quaternion columns \['qw'\]",
        ),
        ("t,time,x,y,z,qx,qy,qz,qw\n", r"line 1: ambiguous: several time columns"),
        ("t,x,y,z,qx,qy,qz,qw\n1,1,2,3,0,0,0,1\n2,1,2,3,0,0,1\n", r"line 3: expected 8 values"),
        ("time_ns,x,y,z,qx,qy,qz,qw\n1.5,1,2,3,0,0,0,1\n", r"line 2: column 1 .*not an integer"),
        ("t,x,y,z,qx,qy,qz,qw\n", r"line 1: header row but no poses"),
    ],
)
def test_bad_pose_files_name_the_line(tmp_path: Path, text: str, pattern: str) -> None:
    p = write(tmp_path, "bad.txt", text)
    with pytest.raises(PoseFileError, match=pattern) as info:
        read_pose_file(p)
    assert str(info.value).startswith(f"{p}: ")  # the message names the file too


@pytest.mark.parametrize("text", ["", "\n  \n", "# only a comment\n"])
def test_empty_pose_file(tmp_path: Path, text: str) -> None:
    with pytest.raises(PoseFileError, match=r"no poses \((file is empty|only comments)"):
        read_pose_file(write(tmp_path, "empty.txt", text))


def test_unreadable_pose_file(tmp_path: Path) -> None:
    with pytest.raises(PoseFileError, match="cannot read"):
        read_pose_file(tmp_path / "missing.txt")
    p = tmp_path / "bin.txt"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(PoseFileError, match="not a text file"):
        read_pose_file(p)


# ------------------------------------------------------------------------------ real KITTI


def test_kitti_real_files_parse_and_agree() -> None:
    with_times = read_pose_file(shared_path("data", "real", "kitti00_gt_poses_with_times.txt"))
    plain = read_pose_file(shared_path("data", "real", "kitti00_gt_poses.csv"))
    seq08 = read_pose_file(shared_path("data", "real", "kitti08_gt_poses_with_times.txt"))
    assert with_times.format == "kitti-times" and plain.format == "kitti"
    assert with_times.trajectory is not None and plain.by_index is not None
    assert len(with_times.trajectory) == 4541 and plain.by_index.shape == (4541, 4, 4)
    assert seq08.trajectory is not None and len(seq08.trajectory) == 4071
    # same numbers row for row (the CSV prints them as 1.0E-11 etc.)
    np.testing.assert_allclose(with_times.trajectory.matrices, plain.by_index, rtol=0, atol=1e-12)
    stamps = with_times.trajectory.stamps_ns
    assert stamps[0] == 0 and stamps[1] == 103_735_900 and bool(np.all(np.diff(stamps) > 0))


def test_kitti_mcap_tf_and_pose_topic_match_ground_truth() -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    mcap_path = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    gt = read_pose_file(
        shared_path("data", "real", "kitti00_gt_poses_with_times.txt"),
        time_offset_ns=KITTI_EPOCH_NS,
    )
    assert gt.trajectory is not None
    trackers = {
        "tf": PoseTracker(Tf()),
        "topic": PoseTracker(Topic("/ground_truth/pose")),
        "auto": PoseTracker(),
    }
    scans: list[tuple[int, dict[str, np.ndarray]]] = []
    with mcap_path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            assert schema is not None
            if schema.name in POSE_SCHEMAS:
                for s in samples_from_message(schema.name, channel.topic, msg):
                    for tracker in trackers.values():
                        tracker.add(s)
            elif channel.topic == "/velodyne_points":
                frame = msg.header.frame_id
                stamp = msg.header.stamp.sec * S + msg.header.stamp.nanosec
                assert frame == "velodyne"
                answers = {k: t.lookup(frame, stamp) for k, t in trackers.items()}
                # the pose messages precede each scan in the log: answered on arrival
                assert all(a.status is LookupStatus.READY for a in answers.values())
                assert answers["tf"].source == answers["auto"].source == "tf:map->velodyne"
                poses = {k: a.matrix for k, a in answers.items() if a.matrix is not None}
                scans.append((stamp, poses))

    assert len(scans) == len(KITTI00_FRAMES)
    tr_inv = np.linalg.inv(TR_00)
    for (stamp, got), frame in zip(scans, KITTI00_FRAMES, strict=True):
        # stamps are the KITTI times (exactly, to the ns) on the 1317354000 s epoch
        assert stamp == int(gt.trajectory.stamps_ns[frame])
        np.testing.assert_array_equal(got["tf"], got["topic"])
        np.testing.assert_array_equal(got["tf"], got["auto"])
        # ground truth is in the left-camera frame; the MCAP holds velodyne poses
        cam = gt.trajectory.matrices[frame]
        velo = tr_inv @ cam @ TR_00
        np.testing.assert_allclose(got["tf"][:3, 3], velo[:3, 3], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got["tf"][:3, :3], velo[:3, :3], rtol=0, atol=1e-6)
        # and the camera-frame pose itself is not what the MCAP holds (the test can fail)
        assert np.abs(got["tf"][:3, 3] - cam[:3, 3]).max() > 0.1 or frame == 0
    frame52 = scans[KITTI00_FRAMES.index(52)][1]["tf"]
    np.testing.assert_allclose(frame52[:3, 3], [48.59, 2.80, 1.33], atol=0.01)


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
def test_written_pose_files_read_back_to_the_same_floats(tmp_path: Path, fmt: str) -> None:
    from scipy.spatial.transform import Rotation

    from cvtstream.errors import InvalidArgumentError
    from cvtstream.sources.pose_files import write_pose_file

    rng = np.random.default_rng(4)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (5, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100, (5, 3))
    stamps = 1_317_354_005_390_861_001 + np.arange(5) * 100_000_007
    path = write_pose_file(tmp_path / f"t.{fmt}", stamps, poses, format=fmt)
    read = read_pose_file(path, format=fmt)
    if fmt == "tum":
        assert read.trajectory is not None
        np.testing.assert_array_equal(read.trajectory.stamps_ns, stamps)  # exact to the ns
        np.testing.assert_allclose(read.trajectory.matrices, poses, atol=1e-12)
    else:
        np.testing.assert_array_equal(read.by_index, poses)  # the 3x4 numbers as they were
    poses[2, 0, 3] = np.nan
    with pytest.raises(InvalidArgumentError, match="finite"):
        write_pose_file(tmp_path / "bad", stamps, poses, format=fmt)
    assert not (tmp_path / "bad").exists()
