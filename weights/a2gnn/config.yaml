model:
  feature_dim: 128
  encoder_blocks: 12
  classifier_blocks: 4
  layers:
  - self
  - cross
  - self
  num_neighbors: 9
  num_groups: 3
  num_heads: 4
  use_maxpool_branch: true
  use_annular_branch: true
  use_angle_embedding: true
  use_color_encoder: true
  classifier_input: bearing_vectors
  sinkhorn_iters: 20
  sinkhorn_eps: 0.1
  bin_score_init: 1.0
  mutual_fallback_max: 12
  match_threshold: 0.5
  loss_log_eps: 1.0e-06
  compute_dtype: float32
data:
  root: data
  train:
  - kind: synthetic
    weight: 30.0
    num_samples: 1600
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 100
    root: ''
    dataset: ''
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts: []
  - kind: released
    weight: 5.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: statue_train
    dataset: statue
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 8.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: kitchen_train
    dataset: kitchen
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 8.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: monstree_train
    dataset: monstree
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 5.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: kermit_train
    dataset: kermit
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 5.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: s06_train
    dataset: s06
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 9.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: fox_all
    dataset: fox
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 8
    topk: 0
    random_topk: null
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 3.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: statue_train
    dataset: statue
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 4.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: kitchen_train
    dataset: kitchen
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 4.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: monstree_train
    dataset: monstree
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 2.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: kermit_train
    dataset: kermit
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 2.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: s06_train
    dataset: s06
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  - kind: released
    weight: 5.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: fox_all
    dataset: fox
    datasets_yml: ''
    split: train
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 8
    topk: 1
    random_topk: true
    outlier_rate:
    - 0.5
    - 0.9
    npts:
    - 16
    - 256
  val:
  - kind: released
    weight: 1.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: sceaux_castle_val
    dataset: sceaux_castle
    datasets_yml: ''
    split: test
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate: []
    npts: []
  - kind: released
    weight: 1.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: british_museum_val
    dataset: british_museum
    datasets_yml: ''
    split: test
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate: []
    npts: []
  - kind: released
    weight: 1.0
    num_samples: 1024
    seed: 0
    scene:
      num_buildings: 4
      plaza_radius:
      - 22.0
      - 40.0
      building_width:
      - 14.0
      - 40.0
      building_height:
      - 8.0
      - 25.0
      building_depth:
      - 8.0
      - 20.0
      num_objects: 5
      num_trees: 3
      skyline_distance:
      - 90.0
      - 140.0
      facade_density: 10.0
      ground_density: 1.5
      object_density: 10.0
      tree_density: 5.0
      skyline_density: 0.15
      window_edge_fraction: 0.35
      sfm_fraction: 0.8
      min_track_length: 2
      min_registered_points: 50
      num_images: 30
      camera_distance:
      - 6.0
      - 60.0
      camera_height:
      - 1.4
      - 2.0
      elevated_camera_prob: 0.1
      elevated_height:
      - 4.0
      - 15.0
      view_azimuth_deg: 55.0
      roll_deg: 4.0
      image_long_side:
      - 1024
      - 1200
      - 1600
      aspect_ratios:
      - 1.3333333333333333
      - 1.5
      portrait_prob: 0.2
      focal_factor:
      - 0.8
      - 1.6
      max_keypoints: 1024
      sfm_features: 4096
      pixel_noise: 0.7
      view_jitter: 0.35
      transient_fraction:
      - 0.0
      - 0.1
      occlusion_margin: 0.5
      max_depth: 150.0
      exposure:
      - 0.7
      - 1.3
      white_balance: 0.08
      color_noise: 8.0
      max_queries: 30
      topk: 10
      min_covis: 3
      overlap_range:
      - 0.35
      - 1.0
    cache_scenes: 256
    root: fox_heldout
    dataset: fox
    datasets_yml: ''
    split: test
    keypoints: SIFT1024
    query_names: []
    exclude_names: []
    only_query_every: 0
    exclude_query_every: 0
    topk: 0
    random_topk: null
    outlier_rate: []
    npts: []
  topk: 1
  npts:
  - 100
  - 256
  outlier_rate:
  - 0.5
  - 0.5
  val_npts:
  - 10
  - 1024
  val_outlier_rate:
  - 0.0
  - 1.0
  inls2d_thres: 0.001
  random_topk: false
  color_jitter:
    probability: 0.75
    brightness: 0.35
    contrast: 0.2
    gamma: 0.2
    channel_gain: 0.05
    noise: 0.03
  buckets:
  - 256
  val_buckets:
  - 256
  - 512
  - 1024
  train_samples: 4000
  prefetch: 2
train:
  steps: 3000
  batch_size: 4
  microbatches: 1
  optimizer: adam
  lr: 0.001
  lr_schedule: warmup_cosine
  warmup_steps: 100
  decay_steps: 3500
  final_lr_fraction: 0.05
  clip_grad_norm: 5.0
  ema_decay: 0.0
  seed: 94
  rpthres: 0.01
  val_batch_size: 0
  log_every: 10
  eval_every: 250
  keep_checkpoints: 1
  best_metric: val_scene_mean_auc_5px
  best_mode: max
  init_from: weights/a2gnn
  distributed: false
  pose_threads: 2
