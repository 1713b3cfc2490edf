"""The tools that run on top of the runtime: benchmarks, characterisation, the ISO campaign."""
