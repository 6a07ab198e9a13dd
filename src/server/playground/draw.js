// Drawing a plan: over the camera image (a pinhole camera above a flat road) and from above.
// Waypoints are in the ego frame at the camera frame: x forward, y left, metres; t in seconds.

const SPEED_MAX = 20; // m/s at the red end of the colour ramp

/** Speed of each segment (from the origin at t = 0 to waypoint 1, then between waypoints). */
export function segmentSpeeds(waypoints) {
  let prev = { t: 0, x: 0, y: 0 };
  return waypoints.map((p) => {
    const dt = p.t - prev.t;
    const v = dt > 0 ? Math.hypot(p.x - prev.x, p.y - prev.y) / dt : 0;
    prev = p;
    return v;
  });
}

/** Blue (stopped) → green → yellow → red (SPEED_MAX and above). */
export function speedColour(v) {
  const u = Math.min(Math.max(v / SPEED_MAX, 0), 1);
  return `hsl(${Math.round(240 * (1 - u))} 85% 48%)`;
}

/**
 * Image pixel of a road point, or null behind / too close to the camera.
 * calib: {focal, cx, horizon} as fractions of the image width / width / height, height_m.
 */
export function project(calib, width, height, x, y) {
  if (!(x > 0.5)) return null;
  const f = calib.focal * width;
  return { u: calib.cx * width - (f * y) / x, v: calib.horizon * height + (f * calib.height_m) / x };
}

/** The camera image with the trajectory on it. */
export function drawCamera(canvas, image, waypoints, calib) {
  const ctx = canvas.getContext("2d");
  if (image) {
    canvas.width = image.width;
    canvas.height = image.height;
    ctx.drawImage(image, 0, 0);
  } else {
    ctx.fillStyle = "#777";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
  }
  if (!waypoints || waypoints.length === 0) return;
  const { width, height } = canvas;
  const speeds = segmentSpeeds(waypoints);
  const scale = Math.max(width / 448, 1);
  // From the bottom centre (the car's nose is below the image) through every waypoint.
  let prev = project(calib, width, height, 1.0, 0);
  waypoints.forEach((p, i) => {
    const q = project(calib, width, height, p.x, p.y);
    if (!q) return;
    if (prev) {
      ctx.strokeStyle = speedColour(speeds[i]);
      ctx.lineWidth = 4 * scale;
      ctx.lineCap = "round";
      ctx.beginPath();
      ctx.moveTo(prev.u, prev.v);
      ctx.lineTo(q.u, q.v);
      ctx.stroke();
    }
    ctx.fillStyle = "#fff";
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 1.5 * scale;
    ctx.beginPath();
    ctx.arc(q.u, q.v, 4 * scale, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    prev = q;
  });
}

/** Top view: x forward is up, y left is left; 3.5 m lanes around the ego car for scale. */
export function drawBev(canvas, waypoints) {
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  const dark = matchMedia("(prefers-color-scheme: dark)").matches;
  ctx.fillStyle = dark ? "#14171c" : "#eef1f4";
  ctx.fillRect(0, 0, width, height);

  const pts = waypoints || [];
  const reach = Math.max(20, ...pts.map((p) => Math.abs(p.x) + 5), ...pts.map((p) => 2 * Math.abs(p.y) + 5));
  const m = (height - 30) / reach; // pixels per metre
  const ox = width / 2;
  const oy = height - 20;
  const to = (x, y) => ({ u: ox - y * m, v: oy - x * m });

  // Grid every 5 m (10 m labelled), lane lines at ±1.75 m and ±5.25 m.
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = dark ? "#9aa4b2" : "#5b6572";
  ctx.strokeStyle = dark ? "#2a3039" : "#d9dee5";
  ctx.lineWidth = 1;
  for (let x = 0; x <= reach; x += 5) {
    const { v } = to(x, 0);
    ctx.beginPath();
    ctx.moveTo(0, v);
    ctx.lineTo(width, v);
    ctx.stroke();
    if (x % 10 === 0) ctx.fillText(`${x} m`, 4, v - 2);
  }
  ctx.strokeStyle = dark ? "#56606e" : "#9aa4b2";
  ctx.setLineDash([6, 6]);
  for (const y of [-5.25, -1.75, 1.75, 5.25]) {
    const a = to(0, y);
    const b = to(reach, y);
    ctx.beginPath();
    ctx.moveTo(a.u, a.v);
    ctx.lineTo(b.u, b.v);
    ctx.stroke();
  }
  ctx.setLineDash([]);

  // The ego car: 1.8 m × 4.5 m, its reference point (the origin) at the front.
  const c = to(0, 0.9);
  ctx.fillStyle = dark ? "#e6e8eb" : "#1b1f24";
  ctx.fillRect(c.u, c.v, 1.8 * m, 4.5 * m);

  const speeds = segmentSpeeds(pts);
  let prev = to(0, 0);
  pts.forEach((p, i) => {
    const q = to(p.x, p.y);
    ctx.strokeStyle = speedColour(speeds[i]);
    ctx.lineWidth = 4;
    ctx.beginPath();
    ctx.moveTo(prev.u, prev.v);
    ctx.lineTo(q.u, q.v);
    ctx.stroke();
    ctx.fillStyle = speedColour(speeds[i]);
    ctx.beginPath();
    ctx.arc(q.u, q.v, 4, 0, 2 * Math.PI);
    ctx.fill();
    prev = q;
  });
}
