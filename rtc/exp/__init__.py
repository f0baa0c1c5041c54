"""The paper's experiments (Lin et al.), each run against a running loop by ``rtc exp NAME``.

One module per experiment, each with a ``main(argv) -> int`` listed in the table
`rtc.cli.exp.EXPERIMENTS`, writing its numbers (JSON) and figure (PNG) under
``{run_dir}/exp/NAME/``; what they share (driving the loop, projecting DM maps, output) is in
`rtc.exp.common`; the full-rate recorder they use is `rtc.ops.record`; ``docs/experiments.md`` puts
each result beside the paper's.

=========  ==================================================================================
latency    DM poke (probe channel 04) to WFS response, frames and ms (`rtc.exp.latency`)
static     closed-loop correction vs injected static Zernike amplitude (`rtc.exp.static`)
dynamic    rejection transfer function from open/closed PSDs under an AR(1) disturbance
stability  selfRM in the closed loop after a drift of the lantern
=========  ==================================================================================
"""
