// Foxglove user script: /register/pose in the plain frame "cam".
//
// The registered femur pose is stamped in "cam#<acquisition index>"; without the index it hangs
// below the camera that /calib/camera places in the "mocap" frame, so the 3D panel shows the femur's
// axes where the registration put it.
import { Input, Message } from "./types";

type PoseStamped = Message<"geometry_msgs/PoseStamped">;

export const inputs = ["/register/pose"];
export const output = "/studio_script/register_pose";

export default function script(event: Input<"/register/pose">): PoseStamped {
  const msg = event.message;
  return { header: { ...msg.header, frame_id: msg.header.frame_id.split("#")[0] }, pose: msg.pose };
}
