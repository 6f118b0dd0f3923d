# The paper's protocol (Section V) for `mmtrack testbed run hardware/testbed/protocol.yaml --out trials/`.
# Every key may be left out: what is missing is this file's value (the paper's). `--dry-run` runs it all
# against the simulated servo, rail, Motive and cameras; a protocol cut down to one trial of each kind is
# the quickest check of a new setup.
fps: 30.0
static:                      # rail distances x servo angles x repetitions, frames recorded per trial
  distances: [0.9, 1.34, 1.78, 2.23]      # metres, lenses to plate
  angles: [0.0, 0.17, -0.34]              # radians, servo (0 = head-on)
  repetitions: 30
  frames: 60
angular:                     # the servo sweeps through sweep_deg, centred on head-on, at each speed
  speeds: [0.05, 0.1, 0.2, 0.4]           # rad/s
  sweep_deg: 40.0
  distance: 1.0
  repetitions: 30
linear:                      # the rail from near to far and back at each speed, the servo head-on
  speeds_cm: [10, 20, 25, 30]             # cm/s
  near: 0.9
  far: 2.2
  repetitions: 5
rail:
  port: /dev/mmtrack-rail                 # 99-mmtrack.rules names the GRBL board
  travel: [0.0, 1.5]                      # metres of carriage travel (GRBL's soft limits)
  distance_at_zero: 0.75                  # lenses to plate with the carriage homed
  positioning_speed: 0.2                  # m/s between trials
servo:
  port: /dev/mmtrack-servo
  id: 1
  positioning_speed: 1.0                  # rad/s between trials
  reply_margin_ms: 0.0                    # added to the SDK's wait for a reply (slow adapters)
cameras:
  left: /dev/video0
  right: /dev/video2
  rgb: /dev/video4                        # the AprilTag camera; "" for none
  rig: ../../calibration/example-rig.yaml # relative to this file
  bodies: plate.yaml                      # the paper's plate: three 30 mm discs
  config: null                            # a tracker.yaml with a camera: section, or the defaults
mocap:
  server: 192.168.1.10                    # the Motive machine
  command_port: 1510
  multicast: null                         # or Motive's group, 239.255.42.99
  camera_body: assembly                   # Motive's rigid body on the camera assembly
  target_body: plate                      # ... and on the plate
  # measured once for the testbed (mocap frame M -> left camera, plate body frame -> its mocap frame P);
  # `mmtrack testbed score` needs them
  T_M_left: null
  T_body_P: null
