# yaml-language-server: $schema=../docs/site.schema.json
#
# Room 209.1 of the Chaoyang Information Building as surveyed in the paper (Table 2,
# Figure 4): 5970 mm (x) by 7647 mm (y). Same content as paper-room.site.json.
# Room frame: mm, origin at the lower-left corner, x right, y up, bearings CCW from +x.
name: room-209
outline:
  - [0, 0]
  - [5970, 0]
  - [5970, 7647]
  - [0, 7647]
reference_points:
  # 160 mm plates on the walls; (x, y) is the centre of the front face.
  - {id: A, kind: plate, x: 0, y: 1406, facing_deg: 0, width_mm: 160}      # left wall, faces +x
  - {id: B, kind: plate, x: 2536, y: 7647, facing_deg: 270, width_mm: 160} # top wall, faces -y
  - {id: C, kind: plate, x: 5970, y: 1406, facing_deg: 180, width_mm: 160} # right wall, faces -x
nodes:
  # heading_deg: room bearing of the X2's 0-degree mark (here pointing +y).
  - id: cart-1
    heading_deg: 90
    initial: {x: 2600, y: 3000}
calibration_points:
  # The paper's measuring points (Table 2; the text calls the first one E, the table D).
  - {id: D, x: 2523, y: 4419}
  - {id: G, x: 3352, y: 4433}
  - {id: H, x: 1748, y: 4411}
  - {id: I, x: 3386, y: 3733}
  - {id: J, x: 2587, y: 3720}
  - {id: K, x: 1751, y: 3703}
  - {id: L, x: 3394, y: 3092}
  - {id: M, x: 2603, y: 3058}
  - {id: N, x: 1764, y: 3035}
