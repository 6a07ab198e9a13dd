// The playground page in Debian's Chromium, headless, driven by playwright-core (no browser
// download). Run by scripts/browser-test.sh, which starts `echovla serve` on the default model.
//
//   node tests/browser/playground.mjs --url http://127.0.0.1:PORT --image IMG --wav WAV --out DIR
//
// Steps (each must hold, else the process exits 1): the page loads under its CSP with no console
// error; an uploaded image + WAV is planned (emotion shown, trajectory drawn on both canvases,
// timings and the kinematic check shown); the fake microphone (a WAV fed by Chromium) streams a
// spoken command over /v1/stream; a second command cancels the first; a typed command, entered
// from the keyboard, streams over HTTP; a server error is shown; at phone width nothing overflows.

import { chromium } from "playwright-core";
import fs from "node:fs";
import path from "node:path";
import { parseArgs } from "node:util";

const { values: args } = parseArgs({
  options: {
    url: { type: "string" },
    image: { type: "string" },
    wav: { type: "string" },
    mic: { type: "string" },
    out: { type: "string", default: "target/browser" },
    chromium: { type: "string", default: "" },
    timeout: { type: "string", default: "120" },
    "keyed-url": { type: "string" },
    key: { type: "string" },
  },
});
for (const need of ["url", "image", "wav"]) {
  if (!args[need]) {
    console.error(`missing --${need}`);
    process.exit(2);
  }
}
const timeout = Number(args.timeout) * 1000;
fs.mkdirSync(args.out, { recursive: true });

// Debian's /usr/bin/chromium is a wrapper script; the browser itself is here.
const executablePath =
  args.chromium || ["/usr/lib/chromium/chromium", "/usr/bin/chromium"].find((p) => fs.existsSync(p));
const browser = await chromium.launch({
  executablePath,
  headless: true,
  args: [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--use-fake-ui-for-media-stream",
    "--use-fake-device-for-media-stream",
    `--use-file-for-fake-audio-capture=${path.resolve(args.mic || args.wav)}`,
  ],
});
const context = await browser.newContext({ viewport: { width: 1280, height: 1000 } });
await context.grantPermissions(["microphone"], { origin: new URL(args.url).origin });
const page = await context.newPage();

const problems = [];
page.on("console", (m) => {
  if (m.type() === "error") problems.push(`console: ${m.text()}`);
});
page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));

const results = [];
async function step(name, body) {
  const started = Date.now();
  try {
    const detail = await body();
    results.push({ step: name, ok: true, ms: Date.now() - started, ...(detail || {}) });
    console.log(`ok   ${name}${detail ? " " + JSON.stringify(detail) : ""}`);
  } catch (e) {
    results.push({ step: name, ok: false, ms: Date.now() - started, error: String(e.message || e) });
    console.log(`FAIL ${name}: ${e.message || e}`);
    await page.screenshot({ path: path.join(args.out, `failed-${results.length}.png`), fullPage: true });
  }
}
const state = (id) => page.locator(`#commands li[data-id="${id}"]`).getAttribute("data-state");
const waitState = (id, wanted) =>
  page.waitForSelector(`#commands li[data-id="${id}"][data-state="${wanted}"]`, { timeout });

/** What a finished plan put on the page. */
async function planShown() {
  const emotion = (await page.textContent("#emotion")).trim();
  if (!["normal", "urgent", "hesitant"].includes(emotion)) throw new Error(`emotion shown: ${emotion}`);
  const waypoints = await page.locator("#waypoints li").count();
  if (waypoints < 1) throw new Error("no waypoint listed");
  for (const id of ["camera", "bev"]) {
    const drawn = Number(await page.getAttribute(`#${id}`, "data-waypoints"));
    if (drawn !== waypoints) throw new Error(`#${id} drew ${drawn} waypoints, ${waypoints} listed`);
  }
  // The trajectory's colours are saturated (hsl … 85 % 48 %); the background grid is grey.
  const coloured = await page.evaluate(() => {
    const c = document.getElementById("bev");
    const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) {
      const max = Math.max(d[i], d[i + 1], d[i + 2]);
      const min = Math.min(d[i], d[i + 1], d[i + 2]);
      if (max - min > 120) n++;
    }
    return n;
  });
  if (coloured < 50) throw new Error(`only ${coloured} trajectory pixels in the bird's-eye view`);
  const timings = await page.locator("#timings tr").count();
  if (timings < 3) throw new Error(`${timings} timing rows`);
  const checks = (await page.textContent("#checks")).trim();
  if (!/feasible|not reported/.test(checks)) throw new Error(`kinematic check shown: ${checks}`);
  return {
    emotion,
    meta_action: (await page.textContent("#meta-action")).trim(),
    waypoints,
    checks,
    acoustic_arousal: (await page.textContent("#acoustic-arousal-value")).trim(),
  };
}

await step("page loads under its CSP and connects", async () => {
  const response = await page.goto(args.url + "/");
  const csp = response.headers()["content-security-policy"] || "";
  if (!csp.includes("default-src 'none'")) throw new Error(`CSP: ${csp}`);
  await page.waitForSelector("#status[data-state=open]", { timeout });
  await page.waitForFunction(() => document.getElementById("ego-speed").value === "8", null, { timeout });
  return { status: (await page.textContent("#status")).trim() };
});

await step("uploaded image + WAV: the plan is streamed and drawn", async () => {
  await page.setInputFiles("#image-file", args.image);
  await page.setInputFiles("#wav-file", args.wav);
  await page.waitForSelector("#send-wav:not([disabled])", { timeout });
  await page.click("#send-wav");
  await waitState("c1", "done");
  const cot = await page.textContent("#cot");
  if (!/Trajectory:/.test(cot)) throw new Error(`chain of thought: ${cot.slice(0, 200)}`);
  const shown = await planShown();
  await page.screenshot({ path: path.join(args.out, "playground.png"), fullPage: true });
  return shown;
});

await step("microphone (Chromium's fake device) streams a command", async () => {
  await page.click("#record");
  await waitState("c2", "listening");
  await page.waitForTimeout(2500);
  await page.click("#record");
  await waitState("c2", "done");
  // Speech went out while "spoken": the server encoded a 2 s chunk before the command ended.
  const early = await page.locator("#timings tr", { hasText: "encoded while speaking" }).locator("td").nth(1).textContent();
  if (!(Number(early) >= 1)) throw new Error(`audio chunks encoded while speaking: ${early}`);
  return { ...(await planShown()), chunks_early: Number(early) };
});

await step("a second command cancels the first", async () => {
  await page.click("#record");
  await waitState("c3", "listening");
  await page.waitForTimeout(500);
  await page.click("#send-wav");
  await waitState("c3", "cancelled");
  await waitState("c4", "done");
  return { first: await state("c3"), second: await state("c4") };
});

await step("a typed command from the keyboard streams over HTTP", async () => {
  await page.focus("#text-command");
  await page.keyboard.type("Turn right at the intersection.");
  await page.keyboard.press("Enter");
  await waitState("c5", "done");
  if (!(await page.isHidden("#error"))) throw new Error(await page.textContent("#error"));
  const cot = (await page.textContent("#cot")).trim();
  if (!cot) throw new Error("nothing streamed");
  // The bundled model was trained on speech only: its plan of typed words may not parse, and
  // the page says so beside the plan rather than as an error.
  return { cot: cot.slice(0, 80), parser: (await page.textContent("#plan-notes")).slice(0, 120) };
});

await step("a server error is shown plainly", async () => {
  await page.setInputFiles("#wav-file", { name: "not.wav", mimeType: "audio/wav", buffer: Buffer.from("not a wav file") });
  await page.click("#send-wav");
  await waitState("c6", "error");
  const message = (await page.textContent("#error")).trim();
  if (!message) throw new Error("no error shown");
  return { message };
});

await step("readable at phone width", async () => {
  await page.setViewportSize({ width: 390, height: 844 });
  await page.waitForTimeout(200);
  const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
  if (overflow > 0) throw new Error(`${overflow} px wider than the screen`);
  await page.screenshot({ path: path.join(args.out, "playground-phone.png"), fullPage: true });
});

if (args["keyed-url"]) {
  await step("with --api-key: refused without the key, plans after it is entered", async () => {
    await page.setViewportSize({ width: 1280, height: 1000 });
    await page.goto(args["keyed-url"] + "/");
    await page.waitForSelector("#status[data-state=closed]", { timeout });
    await page.click("footer details summary");
    await page.fill("#api-key", args.key);
    await page.press("#api-key", "Enter");
    await page.waitForSelector("#status[data-state=open]", { timeout });
    await page.waitForSelector("#send-wav:not([disabled])", { timeout });
    await page.click("#send-wav");
    await waitState("c1", "done");
    return planShown();
  });
  // The refused upgrades before the key was entered log console errors; they are expected here.
  for (let i = problems.length - 1; i >= 0; i--) {
    if (/WebSocket connection to .* failed|status of 401/.test(problems[i])) problems.splice(i, 1);
  }
}

await browser.close();
if (problems.length) results.push({ step: "no console errors", ok: false, error: problems.join(" | ") });
else results.push({ step: "no console errors", ok: true });
fs.writeFileSync(path.join(args.out, "results.json"), JSON.stringify({ executablePath, results }, null, 1));
const failed = results.filter((r) => !r.ok);
console.log(failed.length ? `${failed.length} of ${results.length} failed` : `all ${results.length} passed`);
if (problems.length) console.log(problems.join("\n"));
process.exit(failed.length ? 1 : 0);
