"""femtrack_core: femur tracking from biplane fluoroscopy with a statistical shape model.

Pure Python (numpy, scipy, trimesh); no ROS. Millimetres throughout; pixels are
``(u, v)`` = (column, row). See :mod:`femtrack_core.geometry` for the conventions.
"""

__version__ = "0.1.0"
