# Any image folder (or, with loader video, any video OpenCV reads) and a camera YAML such as
# configs/camera_example.yaml; monocular (two-view initialisation, triangulation), or depth from a
# trained network with --depth-weights; Sim(3) pose graph.
#   semslam run folder PATH --config configs/folder.yaml --opt camera=my_camera.yaml
#   semslam run video FILE.mp4 --config configs/folder.yaml --depth-weights W.pt --opt camera=my_camera.yaml
dataset:
  loader: folder
  options:
    camera: configs/camera_example.yaml
slam:
  depth:
    source: auto  # net with --depth-weights, else mono; --depth net: the shipped net
loops:
  graph_mode: sim3
