# JTML frame 0 (000.png), clicked by eye by a femtrack developer on 3x zoomed crops of Cam1 (view a) and
# Cam2 (view b), with the epipolar lines of the calibrations as a guide; a landmark hidden in a view is not
# clicked there. Not derived from any pose (neither JTML's nor ours): 4 of the implant's landmarks, rough
# (the implant's landmarks register to them with 7.6 mm RMS).
landmarks:
- {name: anterior_flange_tip, view: a, u: 512, v: 458}
- {name: anterior_flange_tip, view: b, u: 508, v: 452}
- {name: distal_condyle_x_pos, view: a, u: 555, v: 689}
- {name: distal_condyle_x_pos, view: b, u: 550, v: 686}
- {name: distal_condyle_x_neg, view: b, u: 673, v: 679}
- {name: posterior_condyle_x_neg, view: a, u: 715, v: 610}
- {name: posterior_condyle_x_neg, view: b, u: 762, v: 610}
