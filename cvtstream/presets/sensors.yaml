# Spinning LiDAR models for `cvtstream synth` (SensorModel fields, one mapping per name).
#
# beam_blocks: (top, bottom, count) in degrees of elevation, z up; the beams of a block are
# evenly spaced from top to bottom inclusive. azimuth_steps: firings per revolution at rate_hz.
# Ranges in metres; range_noise is one standard deviation; max_range is the range at which a
# target of reflectivity 0.5 at normal incidence is still seen (weaker returns fade sooner,
# range ~ (reflectivity * cos(incidence) / 0.5) ** 0.25 * max_range). dropout is the chance
# that any one firing returns nothing. Figures are from the vendors' datasheets.

hdl32e:
  name: Velodyne HDL-32E
  driver: velodyne
  topic: /velodyne_points
  frame_id: velodyne
  beam_blocks: [[10.67, -30.67, 32]]      # 1.33 deg apart
  azimuth_steps: 2250                     # 0.16 deg at 10 Hz (~695k points/s)
  max_range: 100.0
  min_range: 1.0
  range_noise: 0.02
  dropout: 0.005
  projection_preset: hdl32e

hdl64e:
  name: Velodyne HDL-64E S2
  driver: velodyne
  topic: /velodyne_points
  frame_id: velodyne
  beam_blocks: [[2.0, -8.33, 32], [-8.83, -24.33, 32]]   # upper block 1/3 deg, lower 1/2 deg
  azimuth_steps: 2083                     # 0.1728 deg at 10 Hz (KITTI)
  max_range: 120.0
  min_range: 0.9
  range_noise: 0.02
  dropout: 0.005
  projection_preset: hdl64e

vlp16:
  name: Velodyne VLP-16
  driver: velodyne
  topic: /velodyne_points
  frame_id: velodyne
  beam_blocks: [[15.0, -15.0, 16]]        # 2 deg apart
  azimuth_steps: 1800                     # 0.2 deg at 10 Hz
  max_range: 100.0
  min_range: 0.5
  range_noise: 0.03
  dropout: 0.005
  projection_preset: vlp16

os1-128:
  name: Ouster OS1-128
  driver: ouster
  topic: /ouster/points
  frame_id: os_lidar
  beam_blocks: [[22.5, -22.5, 128]]       # rev7: 45 deg, uniform
  azimuth_steps: 1024                     # lidar mode 1024x10
  max_range: 120.0
  min_range: 0.5
  range_noise: 0.03
  dropout: 0.005
  projection_preset: os1-128
