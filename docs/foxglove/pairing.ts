// Foxglove user script: pairing quality, one message per paired frame.
//
// /fluoro/image is stamped on the fluoroscope's clock, /sync/image with its exposure pulse on the MoCap
// clock; both carry the acquisition index in frame_id ("xray_detector#17"). Per paired frame:
// * offset_ms: sync stamp minus image stamp, the clock offset the pairing found (a slope is drift,
//   a jump a wrong pair);
// * skipped: acquisition indices between this pair and the previous one that were not paired (0 when
//   none; a gap is a frame without its pulse).
import { Input } from "./types";

type Output = { index: number; offset_ms: number; skipped: number };

export const inputs = ["/fluoro/image", "/sync/image"];
export const output = "/studio_script/pairing";

type Stamp = { sec: number; nsec?: number; nanosec?: number };

const imageStampMs = new Map<number, number>();
let lastPaired = -1;

function toMs(stamp: Stamp): number {
  return stamp.sec * 1000 + (stamp.nanosec ?? stamp.nsec ?? 0) / 1e6;
}

function indexOf(frameId: string): number {
  const parts = frameId.split("#");
  return parts.length === 2 ? Number(parts[1]) : NaN;
}

export default function script(event: Input<"/fluoro/image"> | Input<"/sync/image">): Output | undefined {
  const index = indexOf(event.message.header.frame_id);
  if (!Number.isInteger(index)) {
    return undefined;
  }
  const stampMs = toMs(event.message.header.stamp as Stamp);
  if (event.topic === "/fluoro/image") {
    imageStampMs.set(index, stampMs);
    return undefined;
  }
  const imageMs = imageStampMs.get(index);
  const skipped = lastPaired < 0 ? 0 : Math.max(index - lastPaired - 1, 0);
  lastPaired = index;
  return { index, offset_ms: imageMs === undefined ? NaN : stampMs - imageMs, skipped };
}
