"""Sources: everything that turns recordings on disk into scans and poses.

Lowest stage of the data flow: it knows MCAP, ROS messages and numpy, never torch or Parquet.
"""
