// Foxglove user script: how far the registration moved each frame's initial pose.
//
// /init/pose (the MoCap-based start) and /register/pose (the refined pose) are both T_cam_from_bone in
// the camera frame, in metres, with the acquisition index in frame_id ("cam#17"). Per registered frame:
// the distance between the two bone origins (mm) and the angle between the two orientations (deg).
// Large values mean the search went far from its start: look at that frame's overlay.
import { Input } from "./types";

type Output = { index: number; translation_mm: number; rotation_deg: number };

export const inputs = ["/init/pose", "/register/pose"];
export const output = "/studio_script/registration_change";

type Pose = {
  position: { x: number; y: number; z: number };
  orientation: { x: number; y: number; z: number; w: number };
};

const initial = new Map<number, Pose>();

function indexOf(frameId: string): number {
  const parts = frameId.split("#");
  return parts.length === 2 ? Number(parts[1]) : NaN;
}

export default function script(event: Input<"/init/pose"> | Input<"/register/pose">): Output | undefined {
  const index = indexOf(event.message.header.frame_id);
  if (!Number.isInteger(index)) {
    return undefined;
  }
  const pose = event.message.pose as Pose;
  if (event.topic === "/init/pose") {
    initial.set(index, pose);
    return undefined;
  }
  const start = initial.get(index);
  if (start === undefined) {
    return undefined;
  }
  const dx = pose.position.x - start.position.x;
  const dy = pose.position.y - start.position.y;
  const dz = pose.position.z - start.position.z;
  const a = pose.orientation;
  const b = start.orientation;
  const dot = Math.min(Math.abs(a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w), 1);
  return {
    index,
    translation_mm: 1000 * Math.sqrt(dx * dx + dy * dy + dz * dz),
    rotation_deg: (2 * Math.acos(dot) * 180) / Math.PI,
  };
}
