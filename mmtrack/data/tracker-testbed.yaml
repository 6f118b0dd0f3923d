# Tracker settings for the paper's testbed: the cameras ride a belt-driven rail and a Dynamixel
# servo, both commanded at constant speed, so the constant-velocity prior can be tight.
# Everything not listed keeps the defaults of ../../tracker.yaml.
smoother:
  acceleration_noise: 0.1           # m/s^2/sqrt(Hz): the rail keeps its speed
  angular_acceleration_noise: 0.15  # rad/s^2/sqrt(Hz): so does the servo
