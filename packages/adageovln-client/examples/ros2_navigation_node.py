"""Example robot loop as a ROS 2 node (a sketch: it is not run by the project's tests).

Image topic in, velocity commands out. The policy's primitives are executed as timed twists:
MOVE_FORWARD = 0.25 m at `linear_speed`, TURN_LEFT / TURN_RIGHT = 15° at `angular_speed`, STOP =
zero velocity and the end of the episode. One primitive per control tick; the next frame is sent
while the current chunk is still being executed (`request_ahead`), as in
`adageovln_client.run_fixed_rate`; a model whose metadata says `observe_between` (k > 1 actions
per call, every frame streamed) also gets the frame after each of a chunk's first k - 1 primitives
(`observe`), and then the next frame is sent only after the chunk (request_ahead 0).

    ros2 run <your_pkg> ros2_navigation_node --ros-args \\
        -p server:=ws://10.0.0.2:8765 -p instruction:="walk past the plant on your left and stop at the door" \\
        -p image_topic:=/zed/zed_node/rgb/image_rect_color

Needs only `adageovln-client` and a ROS 2 Python install (rclpy, sensor_msgs, geometry_msgs);
set ADAGEOVLN_API_KEY in the environment when the server requires a key.
"""

from __future__ import annotations

import math
import os
import threading
from collections import deque

import numpy as np
import rclpy
from adageovln_client import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, PolicyClient, resize_image
from geometry_msgs.msg import Twist
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import Image

FORWARD_M = 0.25
TURN_RAD = math.radians(15.0)


def image_to_rgb(msg: Image) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8 or bgra8) → uint8 [H, W, 3] RGB, without cv_bridge."""
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(msg.encoding)
    if channels is None:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}; publish rgb8/bgr8/rgba8/bgra8")
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    pixels = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)[..., :3]
    return np.ascontiguousarray(pixels[..., ::-1] if msg.encoding.startswith("bgr") else pixels)


class NavigationNode(Node):
    def __init__(self) -> None:
        super().__init__("adageovln_navigation")
        server = self.declare_parameter("server", "ws://127.0.0.1:8765").value
        self.instruction = self.declare_parameter("instruction", "").value
        image_topic = self.declare_parameter("image_topic", "/camera/image_raw").value
        self.linear_speed = float(self.declare_parameter("linear_speed", 0.25).value)  # m/s
        self.angular_speed = float(self.declare_parameter("angular_speed", math.radians(30)).value)  # rad/s
        self.request_ahead = int(self.declare_parameter("request_ahead", 1).value)
        if not self.instruction:
            raise ValueError("set the instruction parameter: -p instruction:='...'")

        self.client = PolicyClient.connect(server, api_key=os.environ.get("ADAGEOVLN_API_KEY"), retries=10)
        self.send_size = tuple(self.client.metadata["image_size"])  # resize on the robot: fewer bytes
        self.observe_between = bool(self.client.metadata.get("observe_between", False))
        if self.observe_between:
            self.request_ahead = 0  # the model streams the frame after every primitive
        self.client.reset(self.instruction)
        self.get_logger().info(f"connected to {server}: {self.client.metadata['model']}")

        self.latest: np.ndarray | None = None
        self.lock = threading.Lock()
        self.chunk: deque[int] = deque()
        self.pending = None
        self.motion_until = self.get_clock().now()
        self.done = False
        self.cmd = self.create_publisher(Twist, "cmd_vel", 10)
        self.create_subscription(Image, image_topic, self.on_image, 1)
        # the control tick: the longest primitive's duration
        period = max(FORWARD_M / self.linear_speed, TURN_RAD / self.angular_speed)
        self.create_timer(period, self.on_tick)
        self.create_timer(0.05, self.on_motion_watchdog)

    def on_image(self, msg: Image) -> None:
        rgb = resize_image(image_to_rgb(msg), self.send_size)
        with self.lock:
            self.latest = rgb

    def send_frame(self) -> bool:
        with self.lock:
            frame = self.latest
        if frame is None:
            return False
        self.pending = self.client.step_async(frame, image_format="jpeg")
        return True

    def observe_frame(self) -> None:
        """The frame after the chunk's previous primitive, between two calls (no answer awaited:
        it shares the step requests' background thread, so it reaches the server first)."""
        with self.lock:
            frame = self.latest
        self.client.observe_async(frame, image_format="jpeg")

    def on_tick(self) -> None:
        if self.done:
            return
        if not self.chunk:
            if self.pending is None and not self.send_frame():
                return  # no image yet
            if not self.pending.done():
                self.publish(0.0, 0.0)  # wait in place for the policy
                return
            result, self.pending = self.pending.result(), None
            self.chunk.extend(result.actions)
        elif self.observe_between:
            self.observe_frame()
        action = self.chunk.popleft()
        self.execute(action)
        if action == STOP:
            self.done = True
            self.get_logger().info("policy said STOP")
            return
        if self.pending is None and len(self.chunk) < self.request_ahead:
            self.send_frame()

    def execute(self, action: int) -> None:
        if action == MOVE_FORWARD:
            self.publish(self.linear_speed, 0.0, FORWARD_M / self.linear_speed)
        elif action in (TURN_LEFT, TURN_RIGHT):
            sign = 1.0 if action == TURN_LEFT else -1.0  # REP 103: +z yaw is to the left
            self.publish(0.0, sign * self.angular_speed, TURN_RAD / self.angular_speed)
        else:
            self.publish(0.0, 0.0)

    def publish(self, linear: float, angular: float, duration_s: float = 0.0) -> None:
        twist = Twist()
        twist.linear.x = linear
        twist.angular.z = angular
        self.cmd.publish(twist)
        self.motion_until = self.get_clock().now() + Duration(seconds=duration_s)

    def on_motion_watchdog(self) -> None:
        """Zero velocity once the primitive's duration has passed."""
        if self.get_clock().now() >= self.motion_until:
            self.cmd.publish(Twist())

    def destroy_node(self) -> None:
        self.cmd.publish(Twist())
        self.client.close()
        super().destroy_node()


def main() -> None:
    rclpy.init()
    node = NavigationNode()
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
