# Values that add one custom gripper to the catalogue:
#   helm install grasp ./helm/grasp-server -f helm/grasp-server/examples/grippers.yaml
#
# `wide_pad`: the built-in parallel jaw with flat 20 x 24 mm pads given as meshes, width
# 10-70 mm. Tool frame: origin at the TCP (midway between the pads at d0_m), +z the approach
# axis, +x the jaw opening axis; metres. Each pad is two triangles wound counter-clockwise
# seen from the part, so their normals face the other finger.
grippers:
  wide_pad: |
    name = "wide_pad"
    description = "parallel jaw with flat 20 x 24 mm pads, width 10-70 mm"
    d_min_m = 0.010
    d_max_m = 0.070
    d0_m = 0.040
    jaw_axis = [1.0, 0.0, 0.0]
    approach_axis = [0.0, 0.0, 1.0]

    [[palm]]
    kind = "box"
    center_m = [0.0, 0.0, -0.060]
    half_extents_m = [0.045, 0.015, 0.015]

    [[fingers]]
    name = "left"
    coupling = -0.5

    [fingers.surface.mesh]
    vertices_m = [
      [-0.020, -0.010, -0.012],
      [-0.020, 0.010, -0.012],
      [-0.020, 0.010, 0.012],
      [-0.020, -0.010, 0.012],
    ]
    triangles = [[0, 1, 2], [0, 2, 3]]
    spacing_m = 0.0015

    [[fingers.collision]]
    kind = "box"
    center_m = [-0.0235, 0.0, -0.0165]
    half_extents_m = [0.003, 0.010, 0.0285]

    [[fingers]]
    name = "right"
    coupling = 0.5

    [fingers.surface.mesh]
    vertices_m = [
      [0.020, -0.010, -0.012],
      [0.020, 0.010, -0.012],
      [0.020, 0.010, 0.012],
      [0.020, -0.010, 0.012],
    ]
    triangles = [[0, 2, 1], [0, 3, 2]]
    spacing_m = 0.0015

    [[fingers.collision]]
    kind = "box"
    center_m = [0.0235, 0.0, -0.0165]
    half_extents_m = [0.003, 0.010, 0.0285]
