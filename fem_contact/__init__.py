"""fem_contact: finite-element node-to-segment contact with elasto-plastic contact laws.

Layers (imports go one way, top to bottom):
``kernels`` (pure numpy laws, NTS kinematics, Newton) -> ``model`` (meshes, bodies, contact,
assembly) -> ``orchestration`` (stepping, case wiring) -> ``interfaces`` (config, output, CLI).
"""

__version__ = "0.1.0"
