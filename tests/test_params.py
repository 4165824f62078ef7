"""Every user-facing parameter is declared once (btf_core.params); the front ends must not drift."""

import argparse
import dataclasses
import importlib.util
import re
from pathlib import Path

import pytest

from btf_core import library, params
from btf_core.cli import build_parser
from btf_core.errors import BTFValueError
from btf_core.synth.generate import SAMPLINGS, SynthOptions

ROOT = Path(__file__).resolve().parents[1]
TABLES = {"prepare": params.PrepareOptions, "extrapolate": params.ExtrapolationParams, "fit": params.FitOptions,
          "synth": SynthOptions, "capture": params.CaptureOptions}
#: the panel's tables: the commands' and where the heavy steps run
PANEL_TABLES = {**TABLES, "cluster": params.ClusterOptions, "textures": params.TextureSetOptions}
REQUIRED = {"prepare": ["a", "--btf", "b", "-o", "c"], "extrapolate": ["--btf", "a", "--scans", "b", "-o", "c"],
            "fit": ["a", "-o", "b"], "synth": ["leather", "-o", "a"], "capture": ["-d", "test:0", "-o", "a"]}


def subparser(command):
    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


@pytest.mark.parametrize("command", TABLES)
def test_each_command_offers_every_declared_option_with_its_default(command):
    parser = subparser(command)
    options = {o: a for a in parser._actions for o in a.option_strings}
    ns = parser.parse_args(REQUIRED[command])
    for p in params.declared(TABLES[command]):
        if not p.cli:
            assert p.option not in options
            continue
        assert p.option in options, p.option
        action = options[p.option]
        assert action.dest == p.field and getattr(ns, p.field) == p.default, (p.key, action.dest)
        if p.choices:
            assert tuple(action.choices) == p.values
    # and what the command builds from them is the dataclass's default
    assert params.from_namespace(TABLES[command], ns) == TABLES[command]()


def test_an_option_given_reaches_the_dataclass():
    ns = subparser("extrapolate").parse_args(REQUIRED["extrapolate"] + ["--theta", "30", "-R", "2", "--blend", "4"])
    p = params.from_namespace(params.ExtrapolationParams, ns)
    assert (p.theta_deg, p.R, p.blend) == (30.0, 2, 4)
    ns = subparser("fit").parse_args(REQUIRED["fit"] + ["--sheen", "off", "--pairs", "64"])
    assert params.from_namespace(params.FitOptions, ns) == params.FitOptions(sheen="off", pairs=64)


def test_the_catalog_takes_the_declared_keys():
    assert set(library.PREPARE_KEYS) == {p.key for p in params.declared(params.PrepareOptions)}
    assert set(library.EXTRAPOLATE_KEYS) == {p.key for p in params.declared(params.ExtrapolationParams)}
    assert set(library.FIT_KEYS) == {p.key for p in params.declared(params.FitOptions)} | {
        p.key for p in params.declared(params.TextureSetOptions)}
    assert library.EXTRAPOLATE_KEYS["theta"] == ("theta_deg", float)


@pytest.mark.parametrize("command", [("extrapolate",), ("library", "build")])
def test_the_heavy_commands_take_where_to_run(command):
    parser = subparser(command[0])
    if len(command) > 1:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[command[1]]
    required = REQUIRED["extrapolate"] if command[0] == "extrapolate" else ["CATALOG.toml", "-o", "lib"]
    ns = parser.parse_args(required + ["--workers", "3"])
    assert params.from_namespace(params.ClusterOptions, ns) == params.ClusterOptions(workers=3)
    ns = parser.parse_args(required + ["--scheduler", "tcp://h:8786"])
    assert params.from_namespace(params.ClusterOptions, ns).scheduler == "tcp://h:8786"
    with pytest.raises(BTFValueError, match="expected one of them"):
        params.ClusterOptions("tcp://h:8786", 2).validate()
    with pytest.raises(BTFValueError, match="workers"):
        params.ClusterOptions(workers=0).validate()


def test_run_flow_takes_the_panels_parameters_with_the_declared_defaults():
    spec = importlib.util.spec_from_file_location("run_flow", ROOT / "scenes" / "run_flow.py")
    run_flow = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_flow)
    a = run_flow.parse(["-o", "x"])
    for step, keys in params.PANEL_KEYS.items():
        table = params.by_key(PANEL_TABLES[step])
        for key in keys:
            assert getattr(a, table[key].field) == table[key].default, key


def test_the_panel_keys_are_declared():
    for step, keys in params.PANEL_KEYS.items():
        assert set(keys) <= set(params.by_key(PANEL_TABLES[step])), step


def _below(p):
    return p.minimum - (1 if p.kind is int else 0.5)


def _validate(cls, **kw):
    cls(**kw).validate()  # the library's own check, as every front end calls it


# The declared bounds are the ones the library enforces: a value at a bound passes, one beyond fails.
BOUNDED = [(cls, p) for cls in TABLES.values() for p in params.declared(cls)
           if (p.minimum is not None or p.maximum is not None) and p.key != "sheen_roughness"]


@pytest.mark.parametrize("cls,p", BOUNDED, ids=[f"{c.__name__}.{p.key}" for c, p in BOUNDED])
def test_declared_bounds_are_the_ones_checked(cls, p):
    extra = {"ws": 1.0} if p.field == "wc" else {"wc": 1.0} if p.field == "ws" else \
        {"blend": 4} if p.field == "blend_sharpen" else {}
    if p.minimum is not None:
        _validate(cls, **{p.field: p.kind(p.minimum), **extra})
        with pytest.raises(BTFValueError):
            _validate(cls, **{p.field: p.kind(_below(p)), **extra})
    if p.maximum is not None:
        _validate(cls, **{p.field: p.kind(p.maximum), **extra})
        with pytest.raises(BTFValueError):
            _validate(cls, **{p.field: p.maximum + (1 if p.kind is int else 0.5), **extra})


def test_choices_are_the_ones_checked():
    with pytest.raises(BTFValueError, match="descriptor 'edges'; expected one of difference, normals"):
        params.ExtrapolationParams(descriptor="edges").validate()
    with pytest.raises(BTFValueError, match="sheen 'maybe'"):
        params.FitOptions(sheen="maybe").validate()
    with pytest.raises(BTFValueError, match="crop 'all'"):
        params.PrepareOptions(crop="all").validate()
    with pytest.raises(BTFValueError, match="sampling 'dome2'"):
        SynthOptions(sampling="dome2").validate()


def test_the_declared_samplings_are_the_ones_there_are():
    from btf_core.sampling import SAMPLINGS as known
    assert [v for v, _, _ in SAMPLINGS] == list(known)


def test_every_declared_parameter_has_help_and_a_known_unit():
    for cls in TABLES.values():
        for p in params.declared(cls):
            assert p.help and p.label and p.unit in ("", "deg", "mm", "px"), p.key
            assert not p.help.endswith("."), p.key  # front ends append the default
            assert p.kind in (float, int, str, bool) or p.convert is not None, p.key  # a tuple needs its parser
            assert (p.default is None) <= p.optional, p.key
            field = next(f for f in dataclasses.fields(cls) if f.name == p.field)
            assert ("_deg" in field.name) == (p.unit == "deg"), p.key  # units in names
            if p.unit in ("mm", "px"):
                assert field.name.endswith("_" + p.unit), p.key


def test_the_parameter_tables_in_the_docs_are_current():
    text = (ROOT / "docs" / "parameters.md").read_text()
    for step, cls in PANEL_TABLES.items():
        m = re.search(rf"<!-- {step} -->\n(.*?)<!-- /{step} -->", text, re.S)
        assert m, step
        assert m.group(1) == params.markdown_table(cls), \
            f"docs/parameters.md: the {step} table is stale; run python tools/parameter_docs.py"


def test_a_bad_number_on_the_command_line_is_named():
    from btf_core.cli import main
    with pytest.raises(SystemExit) as e:
        main(["extrapolate"] + REQUIRED["extrapolate"] + ["-R", "one"])
    assert e.value.code == 2


def test_the_texture_set_choices_are_the_writers():
    from btf_core.fit import textureset
    table = params.by_key(params.TextureSetOptions)
    assert set(table["preset"].values) == set(textureset.PRESETS)
    assert set(table["height_encoding"].values) == set(textureset.HEIGHT_ENCODINGS)
    assert set(table["format"].values) == set(textureset.FORMATS)
    with pytest.raises(BTFValueError, match="texture format 'exr' with preset 'gltf'; expected png"):
        params.TextureSetOptions(format="exr", preset="gltf").validate()
    with pytest.raises(BTFValueError, match="texture-set preset 'maya'; expected one of"):
        params.TextureSetOptions(preset="maya").validate()
