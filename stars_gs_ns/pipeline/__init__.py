"""The chains of stages the commands run: `stages` (the typed stage and its runner, with resume),
`demo` (the `stars-gs demo` chain and the generated-scene stage the benchmark shares)."""
