"""The iteration DAG as data: nine declared stages, outputs with schemas, keys made of the definitions, the README's diagram."""

import dataclasses
import re
from pathlib import Path

import pytest

from scanfleet.config import RunConfig, apply_overrides
from scanfleet.run import dag
from scanfleet.run.dag import FINAL_STAGES, OUTPUT_SCHEMA, STAGES, StageSpec, render_mermaid, render_text
from scanfleet.schema import ARTIFACTS
from scanfleet.variants import VARIANTS, variant_overrides

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_nine_stages_of_the_design_in_walk_order():
    assert [s.name for s in STAGES] == ["ingest", "update_tsdf", "update_gaussians", "prune", "segment", "generate_tasks",
                                        "assign_modes", "cluster", "plan_paths"]


def test_every_declared_output_has_a_schema():
    missing = [(s.name, o) for s in STAGES + FINAL_STAGES for o in s.all_outputs() if OUTPUT_SCHEMA.get(o, o) not in ARTIFACTS]
    assert not missing


def test_declared_sections_and_code_modules_exist():
    sections = {f.name for f in dataclasses.fields(RunConfig)}
    for spec in STAGES + FINAL_STAGES:
        assert set(spec.config_sections) <= sections, spec.name
        assert all(dag.code_module(name) for name in spec.code)
        assert len(spec.code_version()) == 16


def test_inputs_name_earlier_stages_or_outside_values():
    names = [s.name for s in STAGES]
    for i, spec in enumerate(STAGES):
        for item in spec.inputs:
            for alternative in item.split("|"):
                ref = alternative.strip()
                if ref.startswith("<"):
                    continue
                stage, _, artifact = ref.split(" ")[0].partition(".")
                assert stage in names, (spec.name, ref)
                assert artifact in dag.STAGE[stage].all_outputs(), (spec.name, ref)
                assert names.index(stage) < i or "(previous" in item, f"{spec.name} reads a later stage: {ref}"


def test_scanfleet_dag_text_lists_every_stage_with_inputs_and_outputs():
    text = render_text()
    assert text.index("-- after the last iteration --") < text.index("refine_gaussians  [")
    for spec in STAGES + FINAL_STAGES:
        block = text.split(f"{spec.name}  [")[1].split("\n  code:")[0]
        assert all(o in block for o in spec.outputs) and all(i in block for i in spec.inputs)


def test_the_readme_diagram_is_the_generated_one():
    blocks = re.findall(r"```mermaid\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    assert render_mermaid().strip() in [b.strip() for b in blocks], "regenerate it: scanfleet dag --format mermaid"


def test_a_stage_key_changes_with_each_variant_value_its_stage_reads():
    """Variant values reach the keys through the config sections the stages declare (not through a name)."""
    configs = {name: apply_overrides(RunConfig(), variant_overrides(name)) for name in VARIANTS}
    for key in VARIANTS["V6"].values:
        section = key.split(".")[0]
        readers = [s for s in STAGES if section in s.config_sections]
        assert readers, f"{key}: no stage declares the {section} section, so no cache key sees it"
    cluster = dag.stage("cluster")
    assert cluster.config_json(configs["V5"], 0.0) != cluster.config_json(configs["V6"], 0.0)  # Dong vs improved
    assert cluster.config_json(configs["V6"], 0.0) == cluster.config_json(apply_overrides(configs["V6"], {"variant": "V5"}), 0.0)
    plan = dag.stage("plan_paths")
    assert plan.config_json(configs["V5"], 0.0) == plan.config_json(configs["V6"], 0.0)  # one motion model for all
    assert plan.config_json(configs["V6"], 0.0) != plan.config_json(apply_overrides(configs["V6"], {"paths.trajectory_backend": "polyline"}), 0.0)
    assert plan.config_json(configs["V6"], 0.0) != plan.config_json(configs["V6"], 0.5)  # the floor height


def test_a_stage_key_changes_with_its_code():
    spec = dag.stage("assign_modes")
    before = spec.code_version()
    changed = StageSpec(spec.name, spec.inputs, spec.outputs, spec.config_sections, spec.code + ("scanfleet.stages.tasks",))
    assert changed.code_version() != before
    assert spec.config_json(RunConfig(), 0.0) != spec.config_json(apply_overrides(RunConfig(), {"modes.d_local": 3.0}), 0.0)


def test_unknown_format_is_a_clear_error():
    from scanfleet.errors import InputError
    from scanfleet.flows.local import describe_dag

    with pytest.raises(InputError, match="mermaid"):
        describe_dag("svg")
    assert "digraph" in describe_dag("dot")


def test_png(tmp_path):
    path = tmp_path / "dag.png"
    dag.save_png(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_label_tables_join_the_segment_stage_key(monkeypatch, tmp_path):
    from scanfleet.run import dag

    segment_before, ingest_before = dag.stage("segment").code_version(), dag.stage("ingest").code_version()
    copy = tmp_path / "data"
    copy.mkdir()
    for name in ("label_map.tsv", "scannet200_labels.tsv"):
        (copy / name).write_bytes((dag.PACKAGE_ROOT / "data" / name).read_bytes())
    monkeypatch.setattr(dag, "PACKAGE_ROOT", tmp_path)
    assert dag.stage("segment").code_version() == segment_before  # same content, same key
    (copy / "label_map.tsv").write_bytes((copy / "label_map.tsv").read_bytes() + b"# edited\n")
    assert dag.stage("segment").code_version() != segment_before
    assert dag.stage("ingest").code_version() == ingest_before  # a stage without data files is unaffected
