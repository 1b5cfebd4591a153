# Projected model silhouette and extracted image contour of one view, pixels (u, v).
std_msgs/Header header            # stamp of the image pair; frame_id: the view's image frame
string view                       # "view_a" or "view_b"
float32[] silhouette_u
float32[] silhouette_v
float32[] contour_u
float32[] contour_v
