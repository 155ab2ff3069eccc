"""PoseSession: loading checks, session options, inference and fixed-batch chunking."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.errors import PoselectrError
from runtime.metadata import MetadataError
from runtime.session import ModelLoadError, PoseSession


@pytest.fixture
def table():
    return np.arange(36, dtype=np.float32).reshape(3, 12)


def test_loads_metadata_and_infers_rows(model_factory, helpers, table):
    meta = helpers.make_metadata(32, (1, 5, 9))
    s = PoseSession(model_factory(table, meta))
    assert s.metadata == meta
    assert s.input_size == 32 and s.batch_size is None
    out = s.infer(np.zeros((4, 3, 32, 32), np.float32), np.array([2, 0, 1, 2]))
    assert out.dtype == np.float32 and out.shape == (4, 12)
    np.testing.assert_array_equal(out, table[[2, 0, 1, 2]])
    assert s.infer(np.zeros((0, 3, 32, 32), np.float32), np.zeros(0, np.int64)).shape == (0, 12)
    s.warmup()


def test_session_options_for_low_latency(model_factory, table):
    s = PoseSession(model_factory(table), threads=2, optimization="basic")
    so = s._session.get_session_options()
    assert so.intra_op_num_threads == 2
    assert so.inter_op_num_threads == 1
    assert str(so.execution_mode).endswith("ORT_SEQUENTIAL")
    assert str(so.graph_optimization_level).endswith("ORT_ENABLE_BASIC")
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    spin = PoseSession(model_factory(table), spinning=True)._session.get_session_options()
    assert spin.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert s.providers == ["CPUExecutionProvider"]


def test_fixed_batch_graph_runs_in_chunks(model_factory, helpers, table):
    meta = helpers.make_metadata(16, (1, 2, 3))
    for batch in (1, 2):
        s = PoseSession(model_factory(table, meta, batch=batch))
        assert s.batch_size == batch
        idx = np.array([0, 2, 1, 1, 2])
        out = s.infer(np.zeros((5, 3, 16, 16), np.float32), idx)
        np.testing.assert_array_equal(out, table[idx])


def test_missing_file(tmp_path):
    with pytest.raises(ModelLoadError, match="does not exist"):
        PoseSession(tmp_path / "nope.onnx")
    with pytest.raises(ModelLoadError, match="not a file"):
        PoseSession(tmp_path)
    (tmp_path / "empty.onnx").write_bytes(b"")
    with pytest.raises(ModelLoadError, match="empty"):
        PoseSession(tmp_path / "empty.onnx")


def test_not_onnx_and_truncated(tmp_path, model_factory, table):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x89PNG this is not a model" * 20)
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model.*onnxruntime says"):
        PoseSession(junk)
    good = model_factory(table).read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(good[: len(good) // 2])
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model"):
        PoseSession(cut)


def test_metadata_of_a_file_that_is_not_onnx_on_a_base_install(tmp_path, monkeypatch):
    # model-info and bench read the metadata alone; without onnx installed onnxruntime reads it
    from runtime.model_file import metadata_props

    monkeypatch.setitem(__import__("sys").modules, "onnx", None)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x89PNG this is not a model" * 20)
    with pytest.raises(PoselectrError, match="junk.onnx is not an ONNX model"):
        metadata_props(junk)


def test_without_our_metadata(model_factory, table):
    path = model_factory(table, with_metadata=False, extra_props={"author": "someone"})
    with pytest.raises(MetadataError, match="no 'poselectr' metadata.*found: author"):
        PoseSession(path)


def test_unknown_schema_version(model_factory, helpers, table):
    d = json.loads(helpers.make_metadata().to_json())
    d["schema_version"] = 99
    with pytest.raises(MetadataError, match="schema version 99 is not supported"):
        PoseSession(model_factory(table, metadata_json=json.dumps(d)))


def test_malformed_metadata(model_factory, helpers, table):
    with pytest.raises(MetadataError, match="not valid JSON"):
        PoseSession(model_factory(table, metadata_json="{not json"))
    bad = helpers.make_metadata(translation="polar")
    with pytest.raises(MetadataError, match="translation mode 'polar'"):
        PoseSession(model_factory(table, bad))
    bad = helpers.make_metadata(rotation="quaternion")
    with pytest.raises(MetadataError, match="rotation mode 'quaternion'"):
        PoseSession(model_factory(table, bad))
    bad = helpers.make_metadata(std=(0.2, 0.0, 0.2))
    with pytest.raises(MetadataError, match="std must be positive"):
        PoseSession(model_factory(table, bad))


def test_input_shape_disagrees_with_metadata(model_factory, helpers, table):
    meta = helpers.make_metadata(64)
    with pytest.raises(MetadataError, match="32x32 but its metadata says input_size 64"):
        PoseSession(model_factory(table, meta, graph_size=32))


def test_bad_options(model_factory, table):
    path = model_factory(table)
    with pytest.raises(ModelLoadError, match="threads"):
        PoseSession(path, threads=-1)
    with pytest.raises(ModelLoadError, match="optimization level 'max'"):
        PoseSession(path, optimization="max")
    with pytest.raises(ModelLoadError, match="NoSuchExecutionProvider not available"):
        PoseSession(path, providers=["NoSuchExecutionProvider"])


def test_infer_refuses_bad_inputs(model_factory, table):
    s = PoseSession(model_factory(table))
    x = np.zeros((2, 3, 32, 32), np.float32)
    with pytest.raises(PoselectrError, match=r"shape \(B, 3, 32, 32\)"):
        s.infer(np.zeros((2, 3, 16, 16), np.float32), np.zeros(2, np.int64))
    with pytest.raises(PoselectrError, match="float32"):
        s.infer(x.astype(np.float64), np.zeros(2, np.int64))
    with pytest.raises(PoselectrError, match=r"shape \(2,\)"):
        s.infer(x, np.zeros(3, np.int64))
    with pytest.raises(PoselectrError, match=r"\[0, 1\)"):
        s.infer(x, np.array([0, 1]))


def test_files_from_before_the_rotation_field_decode_egocentric(model_factory, helpers, table):
    d = json.loads(helpers.make_metadata().to_json())
    del d["rotation"]
    assert PoseSession(model_factory(table, metadata_json=json.dumps(d))).metadata.rotation == "egocentric"


def test_object_outlines_travel_in_the_metadata(model_factory, helpers, table):
    from dataclasses import replace

    meta = helpers.make_metadata()
    outline = ((0.05, 0.0, -0.05), (0.0, 0.05, 0.05), (-0.05, -0.05, 0.0))
    with_outline = replace(meta, objects=(replace(meta.objects[0], outline=outline),))
    assert PoseSession(model_factory(table, with_outline)).metadata.objects[0].outline == outline
    # files exported before outlines existed read as having none
    d = json.loads(meta.to_json())
    del d["objects"][0]["outline"]
    assert PoseSession(model_factory(table, metadata_json=json.dumps(d))).metadata.objects[0].outline == ()
    d["objects"][0]["outline"] = [[0.1, 0.2]]
    with pytest.raises(MetadataError):
        PoseSession(model_factory(table, metadata_json=json.dumps(d)))
    too_many = replace(meta, objects=(replace(meta.objects[0], outline=((0.0, 0.0, 0.0),) * 65),))
    with pytest.raises(MetadataError, match="outline must be at most 64 finite points"):
        PoseSession(model_factory(table, too_many))


def test_a_crop_geometry_model_is_fed_its_third_input_checked_and_chunked(model_factory, helpers, table):
    meta = helpers.make_metadata(16, (1, 2, 3), crop_geometry=True)
    geo = np.array([[0.1, -0.2, 0.3], [0.0, 0.1, 0.2], [-0.3, 0.2, 0.1], [0.2, 0.2, 0.25]], np.float32)
    idx = np.array([0, 2, 1, 1])
    x = np.zeros((4, 3, 16, 16), np.float32)
    for batch in ("batch", 1, 3):  # dynamic, and fixed batches run in padded chunks
        s = PoseSession(model_factory(table, meta, kind="geometry", batch=batch))
        out = s.infer(x, idx, geo)
        np.testing.assert_array_equal(out[:, 9:], geo)
        np.testing.assert_array_equal(out[:, :9], table[idx, :9])
        s.warmup()
    with pytest.raises(PoselectrError, match=r"crop_geometry\(K, boxes\)"):
        s.infer(x, idx)
    for bad in (geo[:3], geo[:, :2], geo.astype(np.int64), np.where(geo > 0.25, np.nan, geo)):
        with pytest.raises(PoselectrError, match=r"geometry must be \(4, 3\) finite floats"):
            s.infer(x, idx, bad)
    # a model without the input ignores what it is handed
    plain = PoseSession(model_factory(table, helpers.make_metadata(16, (1, 2, 3))))
    np.testing.assert_array_equal(plain.infer(x, idx, geo), table[idx])


def test_crop_geometry_in_the_metadata_and_the_graph_must_agree(model_factory, helpers, table):
    with pytest.raises(ModelLoadError, match="has no input 'crop_geometry'"):
        PoseSession(model_factory(table, helpers.make_metadata(16, (1, 2, 3), crop_geometry=True)))
    with pytest.raises(MetadataError, match="does not belong to this graph"):
        PoseSession(model_factory(table, helpers.make_metadata(16, (1, 2, 3)), kind="geometry"))
    # a file without the input does not write the key, so runtimes from before it read it
    plain = json.loads(helpers.make_metadata(16, (1, 2, 3)).to_json())
    assert "crop_geometry" not in plain
    assert json.loads(helpers.make_metadata(16, (1, 2, 3), crop_geometry=True).to_json())["crop_geometry"] is True
    bad = plain | {"crop_geometry": "yes"}
    with pytest.raises(MetadataError, match="crop_geometry must be true or false"):
        PoseSession(model_factory(table, metadata_json=json.dumps(bad), kind="geometry"))
