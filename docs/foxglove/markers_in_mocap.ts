// Foxglove user script: /mocap/markers in the plain frame "mocap".
//
// Our marker headers carry the C3D frame number after a '#' ("mocap#250", fluo_common/frames.py).
// Foxglove's 3D panel would take every such name for a frame of its own, unconnected to "mocap";
// this script drops the number so that the markers are drawn in the "mocap" frame.
import { Input, Message } from "./types";

type MarkerArray = Message<"visualization_msgs/MarkerArray">;

export const inputs = ["/mocap/markers"];
export const output = "/studio_script/mocap_markers";

export default function script(event: Input<"/mocap/markers">): MarkerArray {
  const markers = event.message.markers.map((marker) => ({
    ...marker,
    header: { ...marker.header, frame_id: marker.header.frame_id.split("#")[0] },
  }));
  return { markers };
}
