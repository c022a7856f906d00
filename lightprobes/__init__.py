"""probebake's domain core: SH3, layouts, tetrahedral mesh, point location, octahedral maps, the volume file.

Pure numpy/scipy/safetensors: the client and every worker import it, so it must stay light.
"""
