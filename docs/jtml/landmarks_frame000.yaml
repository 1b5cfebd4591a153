landmarks:
- name: distal_condyle_x_neg
  view: a
  u: 528.7
  v: 687.1
- name: distal_condyle_x_pos
  view: a
  u: 592.9
  v: 689.2
- name: posterior_condyle_x_neg
  view: a
  u: 649.7
  v: 617.8
- name: posterior_condyle_x_pos
  view: a
  u: 710.5
  v: 619.5
- name: anterior_flange_tip
  view: a
  u: 512.5
  v: 456.1
- name: side_x_neg
  view: a
  u: 595.8
  v: 633.0
- name: side_x_pos
  view: a
  u: 653.1
  v: 666.5
- name: distal_condyle_x_neg
  view: b
  u: 654.6
  v: 678.2
- name: distal_condyle_x_pos
  view: b
  u: 533.6
  v: 684.0
- name: posterior_condyle_x_neg
  view: b
  u: 732.9
  v: 618.3
- name: posterior_condyle_x_pos
  view: b
  u: 611.9
  v: 623.0
- name: anterior_flange_tip
  view: b
  u: 507.3
  v: 449.9
- name: side_x_neg
  view: b
  u: 747.7
  v: 629.7
- name: side_x_pos
  view: b
  u: 530.5
  v: 664.9
