"""Spinning lidars (Velodyne, Ouster, Hesai) on an INS: initialisation without a good nominal.

- :mod:`graphcal.spinning.odometry`: kiss-icp lidar odometry over the scans (per-point times,
  deskew), with a registration quality per scan.
- :mod:`graphcal.spinning.handeye`: the clock offset from rotation rates, then the mounting
  rotation (any mounting, no initial guess) and lever arm from A X = X B, with what the motion
  could not determine named.
"""
