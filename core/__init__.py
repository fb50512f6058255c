"""pdlor: driver stack, physics-backed simulator and learning system for a live-line
multi-peg-in-hole robot (dual UR10, ATI F/T over CAN, RealSense D435i).

Layering: the leaf modules of this root package (``errors``, ``units``, ``geometry``,
``config``, ``clock``) import nothing else from pdlor, so every subpackage may use them. The
top modules (``messages``, ``transport``, ``daemon``, ``client``, ``cli``) may import everything.
"""

from pdlor import _native

__version__ = "0.1.0"

if _native.pure_python_forced():
    _native.install_source_finder()
