// Episode browser: lists the run directories the API serves, with live status from /api/events.
// Viewing only: nothing here sends the control token.
"use strict";

const REFRESH_MS = 5000; // re-list the episodes this often (ms), and after each episode's end
const RECONNECT_MS = 3000; // wait before reconnecting a dropped event stream (ms)
const REFRESH_KINDS = new Set(["episode_done", "aborted", "error", "step_done", "rollouts_scored"]);

let consoleUrl = null;
let refreshTimer = null;

function el(tag, attrs = {}, text = null) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value !== null && value !== undefined) node.setAttribute(key, value);
  }
  if (text !== null) node.textContent = text;
  return node;
}

function episodeUrl(id, suffix) {
  return `/api/episodes/${encodeURIComponent(id)}/${suffix}`;
}

function replayUrl(id) {
  const base = (consoleUrl || "").replace(/\/$/, "");
  return `${base}/?replay=${encodeURIComponent(id)}`;
}

function formatStarted(iso) {
  if (!iso) return "start time unknown";
  const date = new Date(iso);
  return Number.isNaN(date.getTime()) ? iso : date.toLocaleString();
}

function renderEpisode(ep) {
  const item = el("li", { class: "episode", "data-episode-id": ep.id, "data-status": ep.status });
  if (ep.thumbnail) {
    item.append(el("img", { class: "thumb", src: ep.thumbnail, alt: `first view of ${ep.id}` }));
  } else {
    item.append(el("div", { class: "no-thumb" }, "no image yet"));
  }
  const body = el("div", { class: "body" });
  const head = el("div");
  head.append(el("span", { class: `badge status status-${ep.status}` }, ep.status), " ",
              el("strong", {}, ep.task || "unknown task"),
              el("span", { class: "meta" }, ep.seed !== null ? ` seed ${ep.seed}` : ""));
  body.append(head, el("div", { class: "id" }, ep.id));
  const steps = ep.steps_total !== null && ep.steps_completed !== null
    ? `${ep.steps_completed}/${ep.steps_total} task steps, ${ep.steps} executed`
    : `${ep.steps} ${ep.steps === 1 ? "step" : "steps"} executed`;
  body.append(el("div", { class: "meta" }, `${formatStarted(ep.started)} · ${steps}`));
  if (ep.error) body.append(el("div", { class: "err" }, ep.error));
  const links = el("div", { class: "links" });
  if (consoleUrl) {
    links.append(el("a", { href: consoleUrl, target: "_blank", rel: "noopener", class: "console" }, "Console"));
    links.append(el("a", { href: replayUrl(ep.id), target: "_blank", rel: "noopener", class: "replay" }, "Replay"));
  }
  links.append(el("a", { href: episodeUrl(ep.id, "artifacts/events.jsonl"), download: `${ep.id}_events.jsonl`,
                         class: "download-events" }, "Events"));
  links.append(el("a", { href: episodeUrl(ep.id, "recording.rrd"), download: `${ep.id}.rrd`,
                         class: "download-rrd" }, "Recording (.rrd)"));
  links.append(el("a", { href: episodeUrl(ep.id, "artifacts"), target: "_blank", rel: "noopener",
                         class: "artifacts" }, "Artifacts"));
  body.append(links);
  item.append(body);
  return item;
}

function plainText(markdown) {
  // The console's status line is markdown (**bold**, _italic_, `code`, line breaks): show its words only.
  if (!markdown) return "";
  return String(markdown)
    .replace(/\*\*(.+?)\*\*/g, "$1")
    .replace(/(^|\W)_(.+?)_(?=\W|$)/g, "$1$2")
    .replace(/`([^`]*)`/g, "$1")
    .replace(/\s*\n\s*/g, " ")
    .replace(/ {2,}/g, " ")
    .trim();
}

async function getJson(url) {
  const response = await fetch(url, { headers: { Accept: "application/json" } });
  if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
  return response.json();
}

async function loadInfo() {
  const info = await getJson("/api/info");
  consoleUrl = info.console_url;
  const link = document.getElementById("console-link");
  link.href = consoleUrl;
  document.getElementById("live-status").textContent = plainText(info.status) || (info.episode_running
    ? `episode ${info.current_episode} running` : "no episode running");
}

async function loadEpisodes() {
  const errorBox = document.getElementById("load-error");
  try {
    const data = await getJson("/api/episodes");
    const list = document.getElementById("episodes");
    list.replaceChildren(...data.episodes.map(renderEpisode));
    document.getElementById("empty").hidden = data.episodes.length > 0;
    errorBox.hidden = true;
  } catch (err) {
    errorBox.textContent = `Could not list the episodes: ${err.message}`;
    errorBox.hidden = false;
  }
}

function scheduleRefresh(delayMs) {
  if (refreshTimer !== null) clearTimeout(refreshTimer);
  refreshTimer = setTimeout(async () => {
    refreshTimer = null;
    await loadEpisodes();
    scheduleRefresh(REFRESH_MS);
  }, delayMs);
}

function showPending(pending) {
  const box = document.getElementById("pending");
  if (!pending) {
    box.hidden = true;
    box.textContent = "";
    return;
  }
  box.textContent = `Waiting for the operator (${pending.kind}): ${pending.summary}`
    + ` — allowed: ${pending.allowed_actions.join(", ")}`;
  box.hidden = false;
}

function connectEvents() {
  const state = document.getElementById("stream-state");
  const scheme = window.location.protocol === "https:" ? "wss" : "ws";
  const socket = new WebSocket(`${scheme}://${window.location.host}/api/events`);
  socket.addEventListener("open", () => { state.textContent = "live"; });
  socket.addEventListener("message", (msg) => {
    let data;
    try {
      data = JSON.parse(msg.data);
    } catch {
      return;
    }
    if (data.type === "hello" || data.type === "decision") {
      showPending(data.pending);
    } else if (data.type === "event") {
      document.getElementById("live-status").textContent = `step ${data.step}: ${data.kind}`;
      if (REFRESH_KINDS.has(data.kind)) scheduleRefresh(300);
    }
  });
  socket.addEventListener("close", () => {
    state.textContent = "offline";
    setTimeout(connectEvents, RECONNECT_MS);
  });
}

async function main() {
  try {
    await loadInfo();
  } catch (err) {
    document.getElementById("live-status").textContent = `API unreachable: ${err.message}`;
  }
  await loadEpisodes();
  scheduleRefresh(REFRESH_MS);
  connectEvents();
}

main();
