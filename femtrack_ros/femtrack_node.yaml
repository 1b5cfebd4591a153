# femtrack_node parameters with their defaults (femtrack node --ros-args --params-file femtrack_ros/femtrack_node.yaml)
femtrack_node:
  ros__parameters:
    # Tracking mode: 'default' (fast local refinement, GA at t = 0 and on loss) or 'paper' (the published GA every frame)
    mode: "default"
    # Shape model (.npz written by femtrack_core.build_ssm); empty: the embedded default
    model_path: ""
    # Seed of the GA's random generator (same seed, same input: same poses)
    seed: 0
    # Largest stamp difference of the two views' images in a pair, s
    sync_slop: 0.01
    # Unpaired images kept per view while waiting for the other view
    sync_queue_size: 10
    # QoS of the image subscriptions: 'sensor_data' (best effort) or 'reliable'
    image_qos: "sensor_data"
    # Calibration messages: 'xray' (femtrack/XRayCalibration) or 'camera_info' (sensor_msgs/CameraInfo, p in the world frame; see the README)
    calibration_type: "xray"
    # Durability of the calibration subscriptions: 'transient_local' (latched calibrations) or 'volatile'
    calibration_durability: "transient_local"
    # Detector pitch for camera_info calibrations, m
    camera_info_pixel_spacing: 0.0003
    # Edges are kept within this distance of the predicted silhouette, px
    band_px: 25.0
    # Canny smoothing, px
    edge_sigma_px: 2.0
    # Canny low hysteresis threshold (image scaled to [0, 1])
    edge_low_threshold: 0.02
    # Canny high hysteresis threshold (image scaled to [0, 1])
    edge_high_threshold: 0.05
    # A frame is lost if the median silhouette-to-contour distance stays above this after the global search, mm
    lost_residual_mm: 1.5
    # A frame is lost if less than this fraction of the model's silhouette has an image edge within 8 px (lower it for implants, whose inner folds show no edge)
    min_support: 0.4
    # Paired frames waiting for the tracker before new ones are refused (each refused frame still gets a LOST state)
    max_pending_frames: 100
    # Publish overlay images (X-ray, contour green, silhouette red): for inspection; about 8 ms and 6 MB per 1024^2 frame
    publish_overlays: false
    # frame_id of poses, the mesh and the calibrations' geometry
    world_frame: "world"
    # How the images show bone: 'auto' (decided per view at initialisation), 'bright' (bone bright, as DRRs) or 'dark' (bone dark, the usual fluoroscopy display)
    image_polarity: "auto"
    # Where edges are taken: 'auto' (inside the detected image-intensifier disc or collimated rectangle), 'none' (the whole image) or 'MASK_A,MASK_B' (mask image files, non-zero = exposed)
    field_of_view: "auto"
    # The knee: 'auto' (decided from the landmarks at initialisation), 'left' or 'right' (the shape model is mirrored for the other knee)
    side: "auto"
    # For a mesh model_path (.stl, .ply, .obj): YAML of its landmarks, name: [x, y, z] mm in the mesh's coordinates
    model_landmarks: ""
    # Contour edges fitted in default mode: 'all' (bone) or 'outer' (only the outer outline: solid implants show no folds inside their shadow)
    silhouette: "all"
    # Configure and activate at start-up (otherwise wait for lifecycle transitions)
    autostart: true
