# One anatomical landmark clicked in both views, pixel coordinates (u, v).
string name
float64 u_a
float64 v_a
float64 u_b
float64 v_b
