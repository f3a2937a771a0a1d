"""Recording file formats, behind one registry.

``open_any(path, rig)`` opens an ECD folder, ``events.txt``/``events.npz``, HDF5, AEDAT4, a ROS 1
bag or a ROS 2 bag folder as an object with the interface of
:class:`messages.recording.Recording` (:mod:`.registry`). One module a format: :mod:`.ecd` (the
text tables of a recording folder), :mod:`.npz`, :mod:`.hdf5`, :mod:`.aedat4`, :mod:`.rosbag`;
the input checks they all apply are :mod:`.checks`, their other shared helpers :mod:`.common`.
The format libraries (h5py, aedat, rosbags) are imported only by the backend that needs them.
"""

from .registry import FORMATS, RecordingSource, detect, open_any

__all__ = ["FORMATS", "RecordingSource", "detect", "open_any"]
