# mmtrack tracker settings. Every key is optional; the values below are the defaults.
# Use with:  mmtrack track ... --config tracker.yaml   or   Tracker.from_files(..., config="tracker.yaml")
# Unknown keys, wrong types and out-of-range values are refused with a message naming the key.

detection:                      # frame -> blobs (mmtrack/detect.py)
  method: fit                   # fit: weighted fit of a blurred-disc model per blob (at the noise limit)
                                # centroid: plain floor-subtracted centroid of the pixels above the threshold
                                # paper: threshold -> Canny -> outer contours -> ellipse fit, as the paper
  threshold: auto               # auto: background + max(threshold_sigmas * noise, min_contrast); or a grey level
  threshold_sigmas: 6.0
  min_contrast: 8.0             # grey levels above the background, at least
  min_area: 2                   # pixels above the threshold
  max_area: 5000                # larger blobs (the sun, a lamp) are not markers
  max_elongation: 4.0           # sqrt of the second-moment ratio; motion blur elongates markers a little
  min_peak: 0.0                 # brightest pixel above the background
  max_blobs: 64                 # the brightest this many per frame
  cluttered_blobs: 256          # more candidate blobs than this: the frame is measured by centroids (one warning)
  reject_green: true            # colour frames: drop green-dominant (visible-light) pixels
  green_ratio: 1.25
  canny_low: 50.0               # paper method only
  canny_high: 150.0
  psf_sigma_px: 0.7             # fit: the optics' blur the model expects (Gaussian sigma, px); a loose prior
  fit_margin_px: 3              # fit: background pixels around each blob's box
  sigma_floor_px: 0.002         # added to each blob's sigma: the sampled disc is not exactly the model...
  saturated_floor_px: 0.003     # ...or this for a blob with saturated pixels

matching:                       # blobs L, R -> stereo pairs (mmtrack/match.py)
  method: epipolar              # epipolar: rig geometry + global assignment; paper: the paper's Algorithm 1
  max_epipolar_px: 2.0          # row gate once the rig's residual rectification error has been learned
  rectification_tolerance_px: 15.0   # how far off the calibration may be (the gate of the first frames)
  learn_rectification: true     # learn that residual from accepted pairs (a + b u + c v + e disparity)
  learning_window: 3000
  min_depth: 0.1                # metres: the working range, as disparity bounds
  max_depth: 8.0
  radius_weight: 0.2            # cost per pixel of radius difference between the two views
  max_geometry_error_px: 40.0   # Algorithm 1 only
  tie_tolerance_px: 1.0e-06     # Algorithm 1 only: equal errors are "ambiguous correspondence"

triangulation:                  # pairs -> 3-D points (mmtrack/triangulate.py)
  max_reprojection_px: 2.0      # RMS over both views; a pair beyond it is an outlier

identification:                 # points and detections -> bodies (mmtrack/identify.py)
  method: hypotheses            # hypotheses: every assignment the distances allow, tested on the images
                                # distances: the most consistent distance assignment only, as the paper
  distance_tolerance: 0.006     # metres on each pairwise marker distance...
  distance_sigmas: 4.0          # ...or this many sigmas of it, if larger (far markers triangulate worse)
  min_markers: 3
  max_hypotheses: 32            # assignments tested per body and frame, the most complete first
  test_probability: 0.999999    # chi-square test of a hypothesis's per-frame fit
  ambiguity_chi2: 10.0          # the best must beat every conflicting hypothesis by this much, else "ambiguous"
  marker_gate_probability: 0.9999   # association gate of a marker with a detection (identification and tracking)

pose:                           # per-frame pose (mmtrack/pose.py)
  refine: true                  # Gauss-Newton on the stereo reprojection error after Kabsch; false: Arun's pose only

smoother: # the GTSAM sliding-window graph (mmtrack/smoother.py); write `smoother: none` for per-frame poses
  enabled: true
  lag: 0.3                      # seconds in the window
  estimate: filtered            # what `mmtrack track` writes: filtered (latest) or smoothed (lag-delayed)
  smoothed: false               # keep lag-delayed smoothed estimates too (each costs a marginal); estimate: smoothed implies it
  robust_kernel: cauchy         # cauchy, huber, geman_mcclure or none
  kernel_width: 3.0             # in sigmas: inliers keep ~90 % of their weight, a 7-sigma outlier ~15 %
  pixel_sigma_scale: 1.0        # multiplies each detection's own sigma
  pixel_sigma_floor: 0.0        # px, added in quadrature: raise it for calibration error on real rigs
  acceleration_noise: 0.3       # m/s^2/sqrt(Hz): constant-velocity prior (white noise on acceleration)
  angular_acceleration_noise: 0.5   # rad/s^2/sqrt(Hz)
  landmark_sigma: 2.0e-05       # metres: how well bodies.yaml knows its markers (0.0005 for hand-measured ones)
  markers: auto                 # fixed: constants, their uncertainty added to each covariance (cost flat in
                                # the lag); estimated: variables refined by the window (cost grows with its frames);
                                # auto: estimated where the body file states its markers' sigmas (define/refine)

tracking:                       # track management (mmtrack/tracking.py)
  coast_time: 0.5               # seconds an unseen body is predicted (valid = 0) before it is dropped
  gate_probability: 0.999999    # chi-square gate of a frame against the prediction (a correct frame fails 1e-6)
  max_frame_gap: 0.25           # seconds; a longer gap between frames restarts the track
  check_every: 30               # frames between identifications of a followed body (0: never)
  pipelined: false              # detect the next frames in a second process, on a second core (same output)

markers:                        # `mmtrack markers`
  persistent_ids: false         # Kalman-filtered marker identities across frames instead of per-frame indices
  process_noise: 5.0            # m/s^2
  gate_m: 0.05                  # metres

camera:                         # live capture: --left /dev/video0 --right /dev/video2, or --stereo /dev/video0
  width: 0                      # pixels; 0: the rig's image_size (twice its width for a side-by-side --stereo device)
  height: 0
  fps: 30.0
  exposure_us: 500.0            # manual exposure: the paper's minimal exposure (V4L2 counts in 100 us steps)
  gain: 0.0                     # the device's own units
  auto_exposure: false
  fourcc: ""                    # pixel format to ask for (GREY, YUYV, MJPG); "": the device's default
  queue: 2                      # frames buffered per camera; when full the oldest is dropped (and counted)
  pair_window: 0.5              # left and right pair within this many frame periods of each other

publish:                        # --publish ros2 | foxglove, and the frames of --out FILE.bag
  namespace: mmtrack            # topics /<namespace>/<body>/pose
  frame_id: left_camera_optical_frame   # the left camera (ROS optical-frame convention: z forward, x right, y down)
  child_frame: "{body}"         # each body's tf frame; {body} is the body's name
  foxglove_host: 127.0.0.1      # 0.0.0.0 to serve other machines
  foxglove_port: 8765
  wait_for_subscribers: 1.0     # seconds, at start: until every topic has a subscriber (poses sent before reach no one)
