# Geometry of one calibrated X-ray view (point source + planar detector), world frame.
# Lengths in metres. Pixel (u, v): u along columns, v along rows; integers are pixel centres.
std_msgs/Header header            # frame_id: the world frame the geometry is expressed in
geometry_msgs/Point source        # X-ray focal spot, m
geometry_msgs/Point detector_origin  # centre of pixel (u, v) = (0, 0), m
geometry_msgs/Vector3 detector_u  # unit vector along increasing u (columns)
geometry_msgs/Vector3 detector_v  # unit vector along increasing v (rows)
float64 pixel_spacing_u           # detector pitch along u, m
float64 pixel_spacing_v           # detector pitch along v, m
uint32 width                      # image width in pixels (number of columns)
uint32 height                     # image height in pixels (number of rows)
