"""Exporters: our episode files in other dataset formats (``dspv2 export <target>``).

- :mod:`dspv2.data.exporters.lerobot`: LeRobotDataset v3.0.
"""
