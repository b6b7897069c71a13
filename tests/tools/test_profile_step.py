"""benchmarks/profile_step.py: a train step's trace events are attributed to the right layer,
pass and kind.

A two-layer network whose layers differ in kind (a convolution held in a list, a dense
projection under its attribute name) is profiled for real; what is asserted is the
attribution, which would break if XLA's trace stopped carrying ``hlo_op`` or the name stack
lost the layer scopes, not a timing.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

from hmt_jax.tools.bench import load_script

profile_step = load_script(Path(__file__).parents[2] / "benchmarks" / "profile_step.py")


class Tiny(nnx.Module):
    def __init__(self, *, rngs: nnx.Rngs):
        self.convs = nnx.List([nnx.Conv(2, 8, (3, 3), rngs=rngs)])
        self.head = nnx.Linear(8, 4, rngs=rngs)

    def __call__(self, x):
        return self.head(jax.nn.relu(self.convs[0](x)))


def test_profile_attributes_layers_passes_and_kinds():
    model = Tiny(rngs=nnx.Rngs(0))
    x = jnp.ones((2, 16, 16, 2))
    target = jnp.zeros((2, 16, 16, 4))
    seconds, text, wall = profile_step.profile(model, x, target, warmup=1, steps=2)
    assert seconds and wall > 0
    agg = profile_step.aggregate(seconds, text, depth=3)

    assert {"convs[0]", "head", "(optimizer)"} <= set(agg["by_layer"])
    kinds = {(r["layer"], r["kind"]) for r in agg["rows"]}
    assert ("convs[0]", "conv") in kinds and ("head", "dot") in kinds
    passes = {r["pass_"] for r in agg["rows"]}
    assert {"forward", "backward", "optimizer"} <= passes
    # the convolution's kernel and input gradients are backward convolutions of its layer
    assert any(
        r["layer"] == "convs[0]" and r["kind"] == "conv" and r["pass_"] == "backward"
        for r in agg["rows"]
    )
    # the source of the convolution is the line of Tiny.__call__ that called it
    assert any(
        r["source"].startswith("test_profile_step.py:") and r["kind"] == "conv" for r in agg["rows"]
    )
    assert abs(agg["total"] - sum(seconds.values())) < 1e-12
    table = profile_step.format_tables(agg, top=5)
    assert "| convs[0] |" in table and "| conv |" in table


def test_layer_and_pass_reads_the_name_stack():
    f = profile_step.layer_and_pass
    assert f("jit(step)/model/jvp(encoder)/ss2d/in_proj/dot_general", "model") == (
        "encoder/ss2d/in_proj",
        "forward",
    )
    # the backward's name stack repeats the root scope
    assert f("jit(step)/model/transpose(model)/jvp(encoder)/ss2d/mul", "model") == (
        "encoder/ss2d",
        "backward",
    )
    assert f("jit(step)/adam/mul", "model") == ("(optimizer)", "optimizer")
    assert f("", "model") == ("(no source)", "unattributed")


def test_kind_of_looks_inside_fusions():
    text = "\n".join(
        [
            "HloModule jit_step",
            "%fused_a (p: f32[4]) -> f32[4] {",
            "  %p = f32[4]{0} parameter(0)",
            "  %t = f32[4]{0} transpose(%p), dimensions={0}",
            "  ROOT %c = f32[4]{0} copy(%t)",
            "}",
            "%fused_b (p: f32[4]) -> f32[] {",
            "  %p = f32[4]{0} parameter(0)",
            "  ROOT %r = f32[] reduce(%p), dimensions={0}",
            "}",
            "ENTRY %main (x: f32[4]) -> f32[] {",
            "  %x = f32[4]{0} parameter(0)",
            '  %f1 = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a, metadata={op_name="a"}',
            "  %f2 = f32[] fusion(%f1), kind=kLoop, calls=%fused_b",
            '  ROOT %s = f32[4]{0} custom-call(%x), custom_call_target="hmt_selective_scan_fwd"',
            "}",
        ]
    )
    instrs, comps = profile_step.parse_hlo(text)
    assert instrs["f1"]["op_name"] == "a"
    assert profile_step.kind_of(instrs["f1"], comps) == "copy/transpose"
    assert profile_step.kind_of(instrs["f2"], comps) == "reduce"
    assert profile_step.kind_of(instrs["s"], comps) == "scan kernel"
