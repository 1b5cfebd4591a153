# femtrack_node parameters with their defaults (femtrack node --ros-args --params-file femtrack_ros/femtrack_node.yaml)
/**/femtrack_node:
  ros__parameters:
    # Tracking mode: 'default' (fast local refinement, GA at t = 0 and on loss) or 'paper' (the published GA every frame); one of 'paper', 'default'; read-only
    mode: "default"
    # Shape model (.npz written by femtrack_core.datasets.build_ssm), or a surface mesh (.stl, .ply, .obj, mm) of a known shape with model_landmarks; empty: the embedded default; an existing shape model (.npz) or mesh (.stl, .ply, .obj) file, or '' for the embedded default; read-only
    model_path: ""
    # For a mesh model_path: YAML of its landmarks, name: [x, y, z] mm in the mesh's coordinates; an existing YAML file, or '' (an .npz model has its own); read-only
    model_landmarks: ""
    # How a track starts: 'auto' (landmarks or an initial pose when they arrive; until then, and after 2 lost frames in a row, the femur is searched for in the images, a few seconds per search; default mode only: paper mode starts from landmarks or a pose alone, as the paper), 'landmarks' (only landmarks or an initial pose, as the paper; frames wait for them) or 'pose' (only an initial pose; landmarks are refused); one of 'auto', 'landmarks', 'pose'; read-only
    initialisation: "auto"
    # Seed of the GA's random generator (same seed, same input: same poses); an integer in [0, 2147483647]; read-only
    seed: 0
    # Largest stamp difference of the two views' images in a pair; stamps going back by more than this start a new sequence; a number in [0, 10] (s); read-only
    sync_slop: 0.01
    # Unpaired images kept per view while waiting for the other view; an integer in [1, 1000]; read-only
    sync_queue_size: 50
    # QoS of the image subscriptions: 'auto' (reliable, best effort while an image publisher offers only best effort), 'reliable' or 'sensor_data' (best effort); one of 'auto', 'reliable', 'sensor_data'; read-only
    image_qos: "auto"
    # Calibration messages: 'xray' (femtrack/XRayCalibration) or 'camera_info' (sensor_msgs/CameraInfo, p in the world frame; see the README); one of 'xray', 'camera_info'; read-only
    calibration_type: "xray"
    # Durability of the calibration subscriptions: 'transient_local' (latched calibrations) or 'volatile'; one of 'transient_local', 'volatile'; read-only
    calibration_durability: "transient_local"
    # Detector pitch for camera_info calibrations; a number in [1e-06, 0.01] (m); read-only
    camera_info_pixel_spacing: 0.0003
    # Edges are kept within this distance of the predicted silhouette; a number in [1, 500] (px)
    band_px: 25.0
    # Canny smoothing; a number in [0.1, 20] (px)
    edge_sigma_px: 2.0
    # Canny low hysteresis threshold (image scaled to [0, 1]); a number in [0, 1]
    edge_low_threshold: 0.02
    # Canny high hysteresis threshold (image scaled to [0, 1]), >= edge_low_threshold; a number in [0, 1]
    edge_high_threshold: 0.05
    # A frame is lost if the median silhouette-to-contour distance stays above this after the global search; a number in [0.01, 100] (mm)
    lost_residual_mm: 1.5
    # A frame is lost if less than this fraction of the model's outer outline has an image edge of the model's polarity within 4 px; a number in [0, 1]
    min_support: 0.5
    # Default mode: a frame is lost ('pose not determined by the views') if moving the pose 3 mm or turning it 3 deg along its weakest direction changes the outline's point-to-ray distances by less than this RMS (views a few degrees apart barely see depth); 0: no test; a number in [0, 10] (mm)
    min_determinacy_mm: 0.25
    # How the images show bone: 'auto' (decided per view at initialisation), 'bright' (bone bright, as DRRs) or 'dark' (bone dark, the usual fluoroscopy display); one of 'auto', 'bright', 'dark'; read-only
    image_polarity: "auto"
    # Where edges are taken: 'auto' (inside the detected image-intensifier disc or collimated rectangle), 'none' (the whole image) or 'MASK_A,MASK_B' (mask image files, non-zero = exposed); 'auto', 'none' or two existing mask image files 'MASK_A,MASK_B'; read-only
    field_of_view: "auto"
    # The knee: 'auto' (decided from the landmarks at initialisation), 'left' or 'right' (the shape model is mirrored for the other knee); one of 'auto', 'left', 'right'; read-only
    side: "auto"
    # Contour edges fitted in default mode: 'all' (bone) or 'outer' (only the outer outline: solid implants show no folds inside their shadow); one of 'all', 'outer'; read-only
    silhouette: "all"
    # Frames arriving while the tracker is busy: 'latest' (live: only the newest pair waits, each pair it replaces gets a LOST state 'skipped: tracker busy') or 'all' (replays, validation: every frame tracked in order); one of 'latest', 'all'; read-only
    queue_policy: "latest"
    # With queue_policy 'all': paired frames waiting for the tracker before new ones are refused (each refused frame still gets a LOST state); an integer in [1, 100000]
    max_pending_frames: 100
    # Publish overlay images (X-ray, contour green, silhouette red): for inspection; about 8 ms and 6 MB per 1024^2 frame; true or false
    publish_overlays: false
    # frame_id of the poses and parent of model_frame on /tf: the frame of the calibrations' geometry; a non-empty frame id; read-only
    world_frame: "world"
    # tf frame of the tracked model (world_frame -> model_frame on /tf); a non-empty frame id; read-only
    model_frame: "femur"
    # tf frame of the femur's anatomical frame (model_frame -> anatomical_frame on /tf; only for a model with anatomy metadata); a non-empty frame id; read-only
    anatomical_frame: "femur_anatomical"
    # Configure and activate at start-up (otherwise wait for lifecycle transitions); true or false; read-only
    autostart: true
