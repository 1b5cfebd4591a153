landmarks:
- name: distal_condyle_x_neg
  view: a
  u: 528.6
  v: 687.0
- name: distal_condyle_x_pos
  view: a
  u: 592.8
  v: 689.2
- name: posterior_condyle_x_neg
  view: a
  u: 649.5
  v: 617.7
- name: posterior_condyle_x_pos
  view: a
  u: 708.2
  v: 622.0
- name: anterior_flange_tip
  view: a
  u: 513.0
  v: 456.3
- name: side_x_neg
  view: a
  u: 540.3
  v: 670.3
- name: side_x_pos
  view: a
  u: 707.8
  v: 622.0
- name: distal_condyle_x_neg
  view: b
  u: 655.7
  v: 678.1
- name: distal_condyle_x_pos
  view: b
  u: 532.8
  v: 684.0
- name: posterior_condyle_x_neg
  view: b
  u: 733.6
  v: 618.2
- name: posterior_condyle_x_pos
  view: b
  u: 615.1
  v: 625.2
- name: anterior_flange_tip
  view: b
  u: 506.3
  v: 450.1
- name: side_x_neg
  view: b
  u: 710.7
  v: 662.3
- name: side_x_pos
  view: b
  u: 568.5
  v: 625.1
