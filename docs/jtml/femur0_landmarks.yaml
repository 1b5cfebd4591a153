# Landmarks of femur0.stl (JTML, BSD-3), mm in the STL's own coordinates (x medio-lateral,
# y antero-posterior, z proximal): the vertices femtrack_core.datasets.jtml.implant.implant_landmark_vertices
# picks (distal condyles: lowest z either side of x = 0; posterior condyles: extreme y away from the
# flange; anterior flange tip: highest z; sides: extreme x). For model_path:=.../femur0.stl
# model_landmarks:=docs/jtml/femur0_landmarks.yaml.
distal_condyle_x_neg: [-24.373, 0.000, -25.770]
distal_condyle_x_pos: [24.373, 0.000, -25.770]
posterior_condyle_x_neg: [-24.373, -31.779, 0.000]
posterior_condyle_x_pos: [24.373, -31.779, 0.000]
anterior_flange_tip: [14.412, 34.086, 36.769]
side_x_neg: [-37.900, -25.833, 4.071]
side_x_pos: [37.900, -7.397, -19.557]
