"""The processing graph, its cache and plugin discovery (fringescan.plugins.graph/registry)."""

from __future__ import annotations

import importlib.metadata
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from fringescan.plugins import registry as registry_mod
from fringescan.plugins.graph import (
    FORMAT_VERSION,
    Graph,
    GraphError,
    Node,
    Param,
    PluginError,
    Port,
    ResultCache,
    content_hash,
)
from fringescan.plugins.registry import Registry, default_registry, discover
from fringescan.processing.camera import PinholeModel
from fringescan.processing.progress import Cancelled, RecordingProgress, check_cancelled

EXAMPLE_PLUGIN = Path(__file__).resolve().parents[1] / "examples" / "fringescan-example-plugin"

RUNS: list[str] = []  # node ids in the order they ran
DISK = {"image": np.ones((3, 4))}  # what the "source" node reads ("the session folder")


class Source(Node):
    type_name = "test.source"
    category = "test"
    outputs = (Port("image", "image"),)
    params = (Param("path", "str", "session", description="where to read"),)
    cacheable = False  # reads "files": always re-run, output hashed by content

    def run(self, inputs, params, progress):
        RUNS.append("source")
        return {"image": DISK["image"].copy()}


class Scale(Node):
    type_name = "test.scale"
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)
    params = (
        Param("gain", "float", 2.0, range=(0.0, 10.0), unit="", description="factor"),
        Param("label", "str", "", description="display name", affects_result=False),
        Param("mode", "choice", "a", choices=("a", "b")),
        Param("count", "int", 1, range=(0, 5)),
    )

    def run(self, inputs, params, progress):
        RUNS.append(params["label"] or "scale")
        return {"image": inputs["image"] * params["gain"]}


class Add(Node):
    type_name = "test.add"
    inputs = (Port("a", "image"), Port("b", "image", optional=True))
    outputs = (Port("image", "image"),)

    def run(self, inputs, params, progress):
        RUNS.append("add")
        b = inputs.get("b")
        return {"image": inputs["a"] + (0 if b is None else b)}


class Slow(Node):
    """Reports five progress steps and checks for cancellation between them."""

    type_name = "test.slow"
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)

    def run(self, inputs, params, progress):
        RUNS.append("slow")
        for i in range(5):
            check_cancelled(progress)
            progress.update(i / 5, f"step {i}")
        return {"image": inputs["image"] + 1}


class ToPhase(Node):
    type_name = "test.to_phase"
    inputs = (Port("image", "image"),)
    outputs = (Port("phase", "phase"),)

    def run(self, inputs, params, progress):
        return {"phase": inputs["image"]}


class Fail(Node):
    type_name = "test.fail"
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)

    def run(self, inputs, params, progress):
        raise ValueError("the algorithm refused this input")


class Passthrough(Node):
    type_name = "test.any"
    inputs = (Port("value", "any"),)
    outputs = (Port("value", "any"),)

    def run(self, inputs, params, progress):
        return {"value": inputs["value"]}


class GainV2(Node):
    """Version 2 stores the gain as a factor; version 1 stored it in percent."""

    type_name = "test.gain"
    version = 2
    inputs = (Port("image", "image"),)
    outputs = (Port("image", "image"),)
    params = (Param("gain", "float", 1.0, range=(0.0, 10.0)),)

    @classmethod
    def migrate(cls, params, from_version):
        params = dict(params)
        if from_version < 2:
            params["gain"] = params.pop("gain_percent") / 100.0
        return params

    def run(self, inputs, params, progress):
        return {"image": inputs["image"] * params["gain"]}


TEST_NODES = [Source, Scale, Add, Slow, ToPhase, Fail, Passthrough, GainV2]


@pytest.fixture
def reg():
    r = Registry()
    for cls in TEST_NODES:
        assert r.register(cls)
    return r


@pytest.fixture(autouse=True)
def _reset():
    RUNS.clear()
    DISK["image"] = np.ones((3, 4))
    yield
    default_registry.cache_clear()


def chain(reg) -> Graph:
    """source -> a (scale) -> b (scale); ids given so tests can name them."""
    g = Graph(registry=reg)
    g.add_node("test.source", node_id="src")
    g.add_node("test.scale", {"label": "a"}, node_id="a")
    g.add_node("test.scale", {"label": "b", "gain": 3.0}, node_id="b")
    g.connect("src.image", "a.image")
    g.connect("a.image", "b.image")
    return g


# --------------------------------------------------------------------------- building
def test_build_validate_and_execute(reg):
    g = chain(reg)
    assert g.validate() == []
    out = g.execute()
    # exact: 1 * 2 * 3 in floating point
    np.testing.assert_array_equal(out["b"]["image"], np.full((3, 4), 6.0))
    assert set(out) == {"src", "a", "b"}


def test_type_mismatch_refused_naming_both_types(reg):
    g = Graph(registry=reg)
    g.add_node("test.source", node_id="src")
    g.add_node("test.to_phase", node_id="p")
    g.add_node("test.scale", node_id="s")
    g.connect("src.image", "p.image")
    with pytest.raises(ValueError, match=r"'phase'.*'image'"):
        g.connect("p.phase", "s.image")
    # "any" accepts every type, both ways
    g.add_node("test.any", node_id="any")
    g.connect("p.phase", "any.value")
    g.connect("any.value", "s.image")
    assert g.validate() == []


def test_type_mismatch_in_a_file_is_reported(reg):
    d = {"format": "fringescan-graph", "version": 1,
         "nodes": [{"id": "src", "type": "test.source", "version": 1, "params": {}},
                   {"id": "p", "type": "test.to_phase", "version": 1, "params": {}},
                   {"id": "s", "type": "test.scale", "version": 1, "params": {}}],
         "links": [{"from": "src.image", "to": "p.image"}, {"from": "p.phase", "to": "s.image"}],
         "outputs": []}
    problems = Graph.from_dict(d, registry=reg).validate()
    assert len(problems) == 1 and "'phase'" in problems[0] and "'image'" in problems[0]


def test_cycles_refused(reg):
    g = Graph(registry=reg)
    for n in ("x", "y", "z"):
        g.add_node("test.add", node_id=n)
    g.connect("x.image", "y.a")
    g.connect("y.image", "z.a")
    with pytest.raises(ValueError, match="cycle"):
        g.connect("z.image", "x.a")
    with pytest.raises(ValueError, match="cycle"):
        g.connect("x.image", "x.b")
    # a cycle written into a file loads, is reported, and does not run
    d = g.to_dict()
    d["links"].append({"from": "z.image", "to": "x.a"})
    g2 = Graph.from_dict(d, registry=reg)
    assert any(p.startswith("cycle: ") for p in g2.validate())
    with pytest.raises(GraphError, match="cycle"):
        g2.execute()


def test_missing_inputs_unknown_types_and_bad_links_reported(reg):
    g = Graph(registry=reg)
    g.add_node("test.scale", node_id="s")
    assert g.validate() == ["node 's' (test.scale): required input 'image' (image) is not linked"]
    d = g.to_dict()
    d["nodes"].append({"id": "u", "type": "plugin.gone", "version": 1, "params": {"k": 1}})
    d["links"].append({"from": "u.out", "to": "s.image"})
    d["links"].append({"from": "nowhere.x", "to": "u.in"})
    g2 = Graph.from_dict(d, registry=reg)
    problems = "\n".join(g2.validate())
    assert "unknown node type 'plugin.gone'" in problems
    assert "no node 'nowhere'" in problems
    with pytest.raises(GraphError, match="plugin.gone"):
        g2.execute()
    # the unknown node survives a round trip untouched (a missing plugin loses nothing)
    assert g2.to_dict()["nodes"][1] == d["nodes"][1]


def test_structure_edits(reg):
    g = chain(reg)
    with pytest.raises(ValueError, match="already linked"):
        g.connect("src.image", "b.image")
    g.connect("src.image", "b.image", replace=True)
    assert ("src.image", "b.image") in g.links and ("a.image", "b.image") not in g.links
    g.disconnect("src.image", "b.image")
    with pytest.raises(ValueError, match="no link"):
        g.disconnect("src.image", "b.image")
    assert g.validate() == ["node 'b' (test.scale): required input 'image' (image) is not linked"]
    g.add_output("a.image")
    g.remove_node("a")
    assert g.node_ids == ["src", "b"] and g.links == [] and g.outputs == []
    with pytest.raises(KeyError, match="unknown node type"):
        g.add_node("test.nope")
    with pytest.raises(ValueError, match="already exists"):
        g.add_node("test.scale", node_id="b")
    with pytest.raises(ValueError, match="node id"):
        g.add_node("test.scale", node_id="has.dot")
    with pytest.raises(ValueError, match="has no output 'nope'"):
        g.connect("src.nope", "b.image")
    assert g.add_node("test.scale") == "scale"
    assert g.add_node("test.scale") == "scale_2"


def test_set_param_validated(reg):
    g = chain(reg)
    g.set_param("a", "gain", 4)
    assert g.params("a")["gain"] == 4.0 and isinstance(g.params("a")["gain"], float)
    with pytest.raises(ValueError, match=r"node 'a'.*'gain' must lie in \[0.0, 10.0\]"):
        g.set_param("a", "gain", 11.0)
    with pytest.raises(ValueError, match="expects a float"):
        g.set_param("a", "gain", "2")
    with pytest.raises(ValueError, match="finite"):
        g.set_param("a", "gain", float("nan"))
    with pytest.raises(ValueError, match=r"one of \['a', 'b'\]"):
        g.set_param("a", "mode", "c")
    with pytest.raises(ValueError, match="expects an int"):
        g.set_param("a", "count", 1.5)
    with pytest.raises(ValueError, match="expects an int"):
        g.set_param("a", "count", True)
    with pytest.raises(ValueError, match="no parameter 'speed'"):
        g.set_param("a", "speed", 1)
    with pytest.raises(ValueError, match="out of range|must lie"):
        g.add_node("test.scale", {"count": 9})


# --------------------------------------------------------------------------- files
def test_save_load_round_trip(reg, tmp_path):
    g = chain(reg)
    g.add_output("b.image")
    p = tmp_path / "g.json"
    g.save(p)
    raw = json.loads(p.read_text())
    assert raw["format"] == "fringescan-graph" and raw["version"] == FORMAT_VERSION
    assert raw["links"] == [{"from": "src.image", "to": "a.image"},
                            {"from": "a.image", "to": "b.image"}]
    assert raw["nodes"][2] == {"id": "b", "type": "test.scale", "version": 1,
                               "params": {"gain": 3.0, "label": "b", "mode": "a", "count": 1}}
    g2 = Graph.load(p, registry=reg)
    assert g2.to_dict() == g.to_dict()
    np.testing.assert_array_equal(g2.execute()["b"]["image"], g.execute()["b"]["image"])


def test_old_node_version_migrates(reg):
    d = {"format": "fringescan-graph", "version": 1,
         "nodes": [{"id": "src", "type": "test.source", "version": 1, "params": {}},
                   {"id": "g", "type": "test.gain", "version": 1,
                    "params": {"gain_percent": 250.0}}],
         "links": [{"from": "src.image", "to": "g.image"}], "outputs": ["g.image"]}
    g = Graph.from_dict(d, registry=reg)
    node = g.to_dict()["nodes"][1]
    assert node["version"] == 2 and node["params"] == {"gain": 2.5}
    np.testing.assert_array_equal(g.execute()["g"]["image"], np.full((3, 4), 2.5))


def test_newer_versions_refused(reg, tmp_path):
    d = chain(reg).to_dict()
    p = tmp_path / "new.json"
    p.write_text(json.dumps(dict(d, version=FORMAT_VERSION + 1)))
    with pytest.raises(ValueError, match=r"format version 2 is newer .* supports \(1\)"):
        Graph.load(p, registry=reg)
    d["nodes"][1]["version"] = 7
    with pytest.raises(ValueError, match="saved by version 7 of 'test.scale'"):
        Graph.from_dict(d, registry=reg)
    with pytest.raises(ValueError, match="not a fringescan-graph"):
        Graph.from_dict({"nodes": []}, registry=reg)
    p.write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        Graph.load(p, registry=reg)


# --------------------------------------------------------------------------- running
def test_execute_in_topological_order(reg):
    g = Graph(registry=reg)
    # added downstream first: the run order must still follow the links
    g.add_node("test.add", node_id="sum")
    g.add_node("test.scale", {"label": "right"}, node_id="right")
    g.add_node("test.scale", {"label": "left"}, node_id="left")
    g.add_node("test.source", node_id="src")
    g.connect("src.image", "left.image")
    g.connect("src.image", "right.image")
    g.connect("left.image", "sum.a")
    g.connect("right.image", "sum.b")
    assert g.topological_order() == ["src", "right", "left", "sum"]
    out = g.execute()
    assert RUNS == ["source", "right", "left", "add"]
    np.testing.assert_array_equal(out["sum"]["image"], np.full((3, 4), 4.0))


def test_progress_received(reg):
    g = Graph(registry=reg)
    g.add_node("test.source", node_id="src")
    g.add_node("test.slow", node_id="slow")
    g.add_node("test.scale", node_id="s")
    g.connect("src.image", "slow.image")
    g.connect("slow.image", "s.image")
    p = RecordingProgress()
    g.execute(progress=p)
    fractions = [f for f, _ in p.updates]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    # the slow node owns [1/3, 2/3]; its step i of 5 maps to 1/3 + i/15
    inner = [(f, m) for f, m in p.updates if m.startswith("slow: step")]
    assert [m for _, m in inner] == [f"slow: step {i}" for i in range(5)]
    np.testing.assert_allclose([f for f, _ in inner], [1 / 3 + i / 15 for i in range(5)],
                               rtol=0, atol=1e-12)
    assert {m.split(":")[0] for _, m in p.updates} == {"src", "slow", "s"}


def test_cancellation_mid_graph(reg):
    g = Graph(registry=reg)
    g.add_node("test.source", node_id="src")
    g.add_node("test.slow", node_id="slow")
    g.add_node("test.scale", node_id="s")
    g.connect("src.image", "slow.image")
    g.connect("slow.image", "s.image")
    cache = ResultCache()
    # updates: src running, src done, slow running, slow step 0, step 1 -> 5th update
    # reached inside the slow node, whose next check_cancelled raises
    p = RecordingProgress(cancel_after=5)
    with pytest.raises(Cancelled):
        g.execute(progress=p, cache=cache)
    assert RUNS == ["source", "slow"]  # the downstream node never ran
    assert p.updates[-1][1] == "slow: step 1"
    assert len(cache) == 0  # nothing of the cancelled node (or after it) was stored
    # cancelled before the first node: nothing runs at all
    RUNS.clear()
    with pytest.raises(Cancelled):
        g.execute(progress=RecordingProgress(cancel_after=0))
    assert RUNS == []


def test_failing_node_named(reg):
    g = Graph(registry=reg)
    g.add_node("test.source", node_id="src")
    g.add_node("test.fail", node_id="broken")
    g.add_node("test.scale", node_id="after")
    g.connect("src.image", "broken.image")
    g.connect("broken.image", "after.image")
    with pytest.raises(GraphError, match=r"node 'broken' \(test.fail\) failed") as info:
        g.execute()
    assert info.value.node_id == "broken"
    assert isinstance(info.value.__cause__, ValueError)
    assert RUNS == ["source"]


def test_overrides_apply_to_one_run(reg):
    g = chain(reg)
    out = g.execute(overrides={"b": {"gain": 5.0}})
    np.testing.assert_array_equal(out["b"]["image"], np.full((3, 4), 10.0))
    assert g.params("b")["gain"] == 3.0
    with pytest.raises(ValueError, match="must lie"):
        g.execute(overrides={"b": {"gain": -1.0}})
    with pytest.raises(ValueError, match="not in the graph"):
        g.execute(overrides={"zz": {"gain": 1.0}})
    assert RUNS == ["source", "a", "b"]  # bad overrides are refused before anything runs


# --------------------------------------------------------------------------- cache
def test_cache_hits_and_targeted_invalidation(reg):
    g = chain(reg)
    cache = ResultCache()
    g.execute(cache=cache)
    assert RUNS == ["source", "a", "b"]
    # unchanged inputs: the (uncacheable) source re-reads, everything else is a hit
    RUNS.clear()
    out = g.execute(cache=cache)
    assert RUNS == ["source"] and cache.hits == 2
    np.testing.assert_array_equal(out["b"]["image"], np.full((3, 4), 6.0))
    # a result-changing parameter of b: only b (and nothing upstream) re-runs
    RUNS.clear()
    g.set_param("b", "gain", 4.0)
    g.execute(cache=cache)
    assert RUNS == ["source", "b"]
    # a result-changing parameter of a: a and everything downstream re-run
    RUNS.clear()
    g.set_param("a", "gain", 1.0)
    out = g.execute(cache=cache)
    assert RUNS == ["source", "a", "b"]
    np.testing.assert_array_equal(out["b"]["image"], np.full((3, 4), 4.0))
    # affects_result=False: no invalidation
    RUNS.clear()
    g.set_param("a", "label", "renamed")
    g.execute(cache=cache)
    assert RUNS == ["source"]


def test_recapture_to_same_path_invalidates(reg):
    g = chain(reg)
    cache = ResultCache()
    g.execute(cache=cache)
    # same parameters (same "path"), new content on disk: stale results must not be reused
    DISK["image"] = np.full((3, 4), 2.0)
    RUNS.clear()
    out = g.execute(cache=cache)
    assert RUNS == ["source", "a", "b"]
    np.testing.assert_array_equal(out["b"]["image"], np.full((3, 4), 12.0))


def test_cache_lru_and_bytes():
    c = ResultCache(max_entries=2)
    for k in "abc":
        c.put(k, {"v": np.zeros(10)})
    assert "a" not in c and "b" in c and "c" in c
    c.get("b")
    c.put("d", {"v": np.zeros(10)})
    assert "c" not in c and "b" in c  # b was used more recently than c
    c = ResultCache(max_entries=10, max_bytes=200)
    for k in "abc":
        c.put(k, {"v": np.zeros(10)})  # 80 bytes each: at most two fit in 200
    assert len(c) == 2 and c.nbytes == 160
    with pytest.raises(ValueError):
        ResultCache(max_entries=0)


def test_content_hash():
    a = np.arange(12.0).reshape(3, 4)
    assert content_hash(a) == content_hash(a.copy())
    assert content_hash(a) != content_hash(a.reshape(4, 3))  # same bytes, other shape
    assert content_hash(a) != content_hash(a.astype(np.float32))
    assert content_hash({"k": a, "n": [1, 2.0]}) == content_hash({"n": [1, 2.0], "k": a.copy()})
    assert content_hash(1) != content_hash(1.0) != content_hash("1")
    cam = PinholeModel.from_fov((64, 48), 100.0)
    assert content_hash(cam) == content_hash(PinholeModel.from_fov((64, 48), 100.0))
    assert content_hash(cam) != content_hash(PinholeModel.from_fov((64, 48), 101.0))
    # a reader's content hash stands for its (large) arrays
    assert content_hash({"content_hash": "abc", "x": a}) == content_hash(
        {"content_hash": "abc", "x": a + 1})
    assert content_hash({"content_hash": "abc", "x": a}) != content_hash(
        {"content_hash": "abd", "x": a})
    with pytest.raises(TypeError, match="cannot hash"):
        content_hash(object())


# --------------------------------------------------------------------------- declarations
def test_declaration_errors_at_definition():
    with pytest.raises(PluginError, match=r"'test.bad'.*default 20.0|default.*20"):
        class BadDefault(Node):
            type_name = "test.bad"
            params = (Param("gain", "float", 20.0, range=(0.0, 10.0)),)

            def run(self, inputs, params, progress):
                return {}
    with pytest.raises(PluginError, match="not a declared port type"):
        class BadPort(Node):
            type_name = "test.bad_port"
            inputs = (Port("x", "voxels"),)

            def run(self, inputs, params, progress):
                return {}
    with pytest.raises(PluginError, match="run"):
        class NoRun(Node):
            type_name = "test.no_run"
    with pytest.raises(PluginError, match="duplicate param"):
        class Dup(Node):
            type_name = "test.dup"
            params = (Param("a", "int", 1), Param("a", "int", 2))

            def run(self, inputs, params, progress):
                return {}
    with pytest.raises(PluginError, match="choice"):
        class BadChoice(Node):
            type_name = "test.bad_choice"
            params = (Param("m", "choice", "x"),)

            def run(self, inputs, params, progress):
                return {}


def test_node_returning_wrong_ports_is_a_graph_error():
    class Liar(Node):
        type_name = "test.liar"
        outputs = (Port("image", "image"),)

        def run(self, inputs, params, progress):
            return {"picture": np.zeros(2)}

    r = Registry()
    r.register(Liar)
    g = Graph(registry=r)
    g.add_node("test.liar", node_id="l")
    with pytest.raises(GraphError, match=r"missing \['image'\], undeclared \['picture'\]"):
        g.execute()


# --------------------------------------------------------------------------- discovery
class _FakeEntryPoint:
    """Duck-typed entry point whose ``load`` runs arbitrary code (for broken plugins)."""

    def __init__(self, name, load):
        self.name, self.value, self.group = name, f"<fake {name}>", "fringescan.nodes"
        self._load = load

    def load(self):
        return self._load()


def _define_out_of_range_node():
    class OutOfRange(Node):  # fails when the module that declares it is imported
        type_name = "broken.out_of_range"
        params = (Param("threshold", "float", 7.0, range=(0.0, 6.3), unit="rad"),)

        def run(self, inputs, params, progress):
            return {}

    return OutOfRange


@pytest.fixture
def fake_entry_points(monkeypatch):
    """Replace importlib.metadata.entry_points so that group lists ``extra`` after the real ones."""
    real = importlib.metadata.entry_points
    extra: list = []

    def entry_points(**kw):
        found = list(real(**kw))
        if kw.get("group") == "fringescan.nodes":
            found += extra
        return found

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    return extra


def test_broken_plugins_reported_and_skipped(fake_entry_points, caplog):
    fake_entry_points += [
        importlib.metadata.EntryPoint("missing", "fringescan_no_such_plugin:NODES",
                                      "fringescan.nodes"),
        _FakeEntryPoint("out_of_range", _define_out_of_range_node),
        _FakeEntryPoint("not_a_node", lambda: [42]),
        _FakeEntryPoint("duplicate", lambda: Scale),
        _FakeEntryPoint("duplicate_again", lambda: (lambda: [Scale])),  # a factory
    ]
    with caplog.at_level(logging.WARNING, logger="fringescan.plugins"):
        reg = discover()
    errors = dict(reg.errors)
    assert set(errors) == {"missing", "out_of_range", "not_a_node", "duplicate_again"}
    assert "ModuleNotFoundError" in errors["missing"]
    assert "default" in errors["out_of_range"] and "6.3" in errors["out_of_range"]
    assert "not a Node subclass" in errors["not_a_node"]
    assert "duplicate node type 'test.scale'" in errors["duplicate_again"]
    assert {r.name for r in caplog.records} == {"fringescan.plugins"} and len(caplog.records) == 4
    # the healthy plugins are all there
    assert "test.scale" in reg and "phase.phase_set" in reg and reg.origin("phase.phase_set") == (
        "builtin")


def test_third_party_plugin_discovered(fake_entry_points, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE_PLUGIN))
    text = (EXAMPLE_PLUGIN / "pyproject.toml").read_text()
    # the entry point exactly as the example's pyproject.toml declares it
    line = next(s for s in text.splitlines() if s.startswith("example = "))
    value = line.split("=", 1)[1].strip().strip('"')
    fake_entry_points.append(importlib.metadata.EntryPoint("example", value, "fringescan.nodes"))
    default_registry.cache_clear()
    reg = default_registry()
    assert reg.errors == []
    assert "example.relative_modulation_mask" in reg.types() and reg.origin(
        "example.relative_modulation_mask") == "example"
    # and it runs in a graph next to a test node
    reg.register(Source)
    g = Graph()  # the default registry
    g.add_node("test.source", node_id="src")
    g.add_node("example.relative_modulation_mask", {"fraction": 0.5}, node_id="m")
    with pytest.raises(ValueError, match="'image' does not match input type 'modulation'"):
        g.connect("src.image", "m.modulation")
    assert registry_mod.default_registry() is reg


def test_entry_point_listing_failure_is_not_fatal(monkeypatch):
    def boom(**kw):
        raise RuntimeError("corrupt metadata")

    monkeypatch.setattr(importlib.metadata, "entry_points", boom)
    reg = discover()
    assert reg.types() == [] and "corrupt metadata" in reg.errors[0][1]
