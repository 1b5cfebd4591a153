std_msgs/Header header            # stamp of the image pair; frame_id: world
uint8 STATUS_OK=0
uint8 STATUS_INITIALISING=1
uint8 STATUS_LOST=2
uint8 STATUS_BAD_INPUT=3
uint8 STATUS_WAITING_FOR_LANDMARKS=4
uint8 status
string message                    # human-readable reason for a non-OK status
uint64 frame_index                # index of the paired input frame, from 0
geometry_msgs/Pose pose           # model frame -> world, position in m
float64 scale                     # isotropic scale of the model (1 = SSM size)
float64[] shape_weights           # SSM weights alpha (mm, eigenvector scale)
float64 cost                      # mean point-to-ray distance over contour pixels, m
uint32 generations                # optimiser iterations/generations used
uint32 cost_evaluations
float64 latency                   # image pair received -> pose published, s
float64[36] covariance            # pose covariance (x, y, z, rot x, rot y, rot z), m and rad
# Status INITIALISING from landmarks (empty / 0 otherwise): what the clicks say, per landmark of the model
string[] landmark_names           # the model's landmarks, the order of the two arrays below
float64[] landmark_ray_gaps       # m, shortest distance between the landmark's two rays (NaN: not in both views)
float64[] landmark_residuals      # m, registered model landmark to its triangulated point, or to its ray if
                                  # clicked in one view (NaN: not clicked)
float64 landmark_rms              # m, RMS of the residuals: the similarity's residual
builtin_interfaces/Time initialisation_stamp  # INITIALISING: the stamp the landmarks or initial pose carry
