"""nerfstudio MethodSpecifications registered by stars-gs-ns (entry point group
`nerfstudio.method_configs`)."""
