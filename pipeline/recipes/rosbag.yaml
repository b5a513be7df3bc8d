# ROS 2 bags or MCAP recordings with sensor_msgs/Image and CameraInfo (e.g. RealSense).
inherit: base
ingest:
  format: rosbag
