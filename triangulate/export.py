"""Former home of the C3D and TRC files, kept so that old imports work: see :mod:`mocap.motion_files`."""

from mocap.motion_files import ExportError, read_c3d, read_trc, write_c3d, write_trc

__all__ = ["ExportError", "read_c3d", "read_trc", "write_c3d", "write_trc"]
