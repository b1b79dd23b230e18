# Any image folder (or, with loader video, any video OpenCV reads) and a camera YAML such as
# configs/camera_example.yaml; depth from a trained network, Sim(3) pose graph.
#   semslam run folder PATH --config configs/folder.yaml --depth-weights W.pt --opt camera=my_camera.yaml
#   semslam run video FILE.mp4 --config configs/folder.yaml --depth-weights W.pt --opt camera=my_camera.yaml
dataset:
  loader: folder
  options:
    camera: configs/camera_example.yaml
slam:
  depth:
    source: net
loops:
  graph_mode: sim3
