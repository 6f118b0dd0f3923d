bodies:
- name: plate
  id: 1
  marker_diameter: 0.03
  markers:
  - [-0.09, -0.05, 0.0]
  - [0.07, -0.05, 0.0]
  - [0.06, 0.075, 0.0]
