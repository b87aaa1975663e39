"""Importers: convert real-robot recordings into the episode format (``dspv2 import <source>``).

- :mod:`dspv2.data.importers.astribot`: the DSPv2 authors' raw Astribot S1 HDF5 layout.
"""

from dspv2.data.importers.common import ImportReport, SourceFormatError

__all__ = ["ImportReport", "SourceFormatError"]
