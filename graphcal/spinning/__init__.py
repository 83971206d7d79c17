"""Spinning lidars (Velodyne, Ouster, Hesai) on an INS: initialisation and calibration.

- :mod:`graphcal.spinning.odometry`: kiss-icp lidar odometry over the scans (per-point times,
  deskew), with a registration quality per scan.
- :mod:`graphcal.spinning.handeye`: the clock offset from rotation rates, then the mounting
  rotation (any mounting, no initial guess) and lever arm from A X = X B, with what the motion
  could not determine named.
- :mod:`graphcal.spinning.drive`: the scans read and initialised (odometry, hand-eye), grouped
  into chunks of consecutive revolutions that the adjustment treats as runs.
- :mod:`graphcal.spinning.problem`: every chunk on one trajectory, pairs far apart in time.
- :mod:`graphcal.spinning.relative`: kiss-icp's motion over each node step as a relative-pose
  factor where GNSS is weak, weighted by its spread against the navigation.
- :mod:`graphcal.spinning.timing`: the clock offset's first steps beside the factor graph
  (profile Gauss-Newton steps on fresh associations); from there it is a variable of the graph.
- :mod:`graphcal.spinning.calibrate`: the whole calibration and its result (R_bs, lever-arm
  sigma, clock offset, the hand-eye peer, what is weak and which manoeuvre fixes it).
"""
