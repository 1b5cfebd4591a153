std_msgs/Header header            # stamp: the frame (image pair) the clicks belong to
Landmark[] landmarks
