# Projection presets for cvtstream.projection (ProjectionConfig fields, one mapping per name).
#
# Angles are degrees of elevation in a z-up frame, positive up; fov_up maps to the top of row 0,
# fov_down to the bottom of the last row. Distances are metres.
#
# official-nclt is exactly the released CVTNet configuration (BIT-MJY/CVTNet config/config.yml,
# tools/gen_ri_bev.py) and is bit-exact on shared/reference/projection/*.npz. Use it with the
# released weights. Its FOV is the HDL-32E datasheet FOV upside down (see the module docstring):
# on an upright z-up sensor it clamps every beam below -10.67 deg into row 31.
#
# The other presets are sensor-correct: datasheet FOV, z up. Apart from hdl64e (the paper's KITTI
# setup) each is exactly ProjectionConfig.for_sensor(fov_up_deg=..., fov_down_deg=..., beams=...)
# with its defaults: 32 x 900, range bands 4 x 15 m to max_range 60 (the paper's choice for its
# 32-beam sensors), height bands [-h - 1.25, -h + 0.25, 0, 1.5, 5] and BEV offset h for a sensor
# h = 1.75 m above the ground (the mount height is not a property of the sensor; change it for
# your vehicle). "measured" below is the elevation range of the real scans in shared/data/real,
# seen from the frame origin (so points near the sensor spread a little past the beam angles).

official-nclt:
  # Released config.yml: fov_up 30.67, fov_down -10.67, proj_H 32, proj_W 900,
  # range_th [0, 15, 30, 45, 60], height_th [-4, 0, 4, 8, 12]; max range = max(range_th);
  # bev_projection() adds a hard-coded kitti_lidar_height = 2.
  fov_up_deg: 30.67
  fov_down_deg: -10.67
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-4, 0, 4, 8, 12]
  max_range: 60
  bev_height_offset: 2.0
  include_all_layers: true

hdl32e:
  # Velodyne HDL-32E (NCLT's sensor), upright: datasheet vertical FOV +10.67 to -30.67 (41.34 deg,
  # 32 lasers 1.33 deg apart). Not for NCLT as the released reader delivers it: there the beams
  # run from +30.6 down to -10.9 deg (measured on the NCLT fixture), which official-nclt fits.
  fov_up_deg: 10.67
  fov_down_deg: -30.67
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true

hdl64e:
  # Velodyne HDL-64E S2 (KITTI): datasheet vertical FOV +2.0 to -24.8 (26.8 deg). Measured on
  # the KITTI 00 fixtures: -25.7 to +4.7 from the origin, +2.6 at the top for points beyond
  # 20 m, about 5 % of points above +2 (they clamp into row 0). Bands are the paper's KITTI
  # bands (Sec. IV: ranges [0,15,30,45,80] "to keep the same maximum range as existing works",
  # heights [-3,-1.5,0,1.5,5]); offset 1.73 = KITTI's Velodyne mount height.
  fov_up_deg: 2.0
  fov_down_deg: -24.8
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 80]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 80
  bev_height_offset: 1.73
  include_all_layers: true

vlp16:
  # Velodyne VLP-16 (Puck): datasheet vertical FOV +15 to -15 (16 lasers 2 deg apart).
  # Measured (nebula VLP16 scan): -13.0 to +15.0, one cluster per odd degree.
  fov_up_deg: 15.0
  fov_down_deg: -15.0
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true

os1-64:
  # Ouster OS1-64, rev7 datasheet: 45 deg vertical FOV, +22.5 to -22.5 (uniform beams).
  # (Rev6 and earlier: 42.4 / 33.2 deg; both fit inside.) No OS1-64 recording in shared/.
  fov_up_deg: 22.5
  fov_down_deg: -22.5
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true

os1-128:
  # Ouster OS1-128, rev7 datasheet: 45 deg vertical FOV, +22.5 to -22.5.
  # Measured (ouster-sdk OS1-128 scans): -21.4 to +21.2.
  fov_up_deg: 22.5
  fov_down_deg: -22.5
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true

hesai-xt32:
  # Hesai PandarXT-32 (the paper's self-recorded sensor): datasheet vertical FOV 31 deg,
  # +15 to -16 (32 channels 1 deg apart). Measured (nebula XT32 scan): -16.0 to +15.0.
  fov_up_deg: 15.0
  fov_down_deg: -16.0
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true

hesai-pandar64:
  # Hesai Pandar64: datasheet vertical FOV 40 deg, +15 to -25 (0.167 deg apart near the
  # horizon, sparse below -6). Measured (nebula Pandar64 scan): -24.9 to +14.9.
  fov_up_deg: 15.0
  fov_down_deg: -25.0
  height: 32
  width: 900
  range_bands: [0, 15, 30, 45, 60]
  height_bands: [-3, -1.5, 0, 1.5, 5]
  max_range: 60
  bev_height_offset: 1.75
  include_all_layers: true
