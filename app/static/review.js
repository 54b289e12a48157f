// TIMR Studio landing page, the segment workflow (app/annotation): keyframes that re-track
// their neighbouring segments, the segments' state, and the review list (click a frame to
// jump there; "accept" makes it a keyframe). Loaded after app.js; uses its globals
// (state, api, el, $, showFrame, boxInputs, draw).
"use strict";

const review = {
  videoId: null, revision: -1, segments: [], items: [], track: new Map(), busy: false,
  workflow: null, // the video's workflow settings (GET/PUT .../workflow), null before it has one
};

function reviewSection() {
  let section = $("review-section");
  if (section) return section;
  section = el("section", { id: "review-section", hidden: "" },
    el("h2", {}, "Keyframes, segments and review"),
    el("p", { class: "muted" },
      "A keyframe re-tracks only the segments next to it (forward and backward, merged). ",
      "Magenta: the merged track. The review list ranks frames to check."),
    el("div", { class: "buttons" },
      el("label", {}, "tracker ",
        el("select", { id: "wf-tracker" },
          el("option", { value: "timr-mt" }, "TIMR MT"),
          el("option", { value: "timr-st" }, "TIMR ST"),
          el("option", { value: "csrt" }, "CSRT"))),
      el("label", {
        title: "TIMR parameters of the segments tracked from now on, KEY=VALUE, comma-separated "
          + "(the list: /api/tracker-params); empty: the server's. Segments tracked already keep theirs.",
      }, "parameters ",
        el("input", { type: "text", id: "wf-params", size: "30", placeholder: "e.g. lost_follow=0.3" })),
      el("label", {
        title: "tracked: each box as the tracker sized it; keyframes: each box keeps the tracked "
          + "centre and takes the keyframes' size (a fixed-size annotation convention). "
          + "Changes the merged track at once.",
      }, "box size ",
        el("select", { id: "wf-size", onchange: changeSize },
          el("option", { value: "track" }, "tracked"),
          el("option", { value: "keyframes" }, "keyframes'"))),
      el("button", { type: "button", id: "add-keyframe", onclick: addKeyframe },
        "Keyframe here (re-track segments)"),
      el("button", { type: "button", id: "delete-keyframe", onclick: deleteKeyframe },
        "Delete keyframe here"),
      el("span", { id: "review-status", class: "muted" })),
    el("div", { class: "viewer-row" },
      el("div", {}, el("h3", {}, "Segments"),
        el("table", { id: "segments" },
          el("thead", {}, el("tr", {}, el("th", {}, "frames"), el("th", {}, "method"),
            el("th", {}, "tracker"), el("th", {}, "state"), el("th", {}, ""))),
          el("tbody"))),
      el("div", {}, el("h3", {}, "Review list"),
        el("ol", { id: "review-list" }))));
  $("viewer").after(section);
  return section;
}

async function addKeyframe() {
  if (!state.video) return;
  try {
    const v = state.video.id;
    await putWorkflow(v);
    const out = await api("POST", `/api/videos/${v}/keyframes`, { frame: state.frame, box: boxInputs() });
    state.keyframes = new Map(out.keyframes.map((k) => [k.frame, k.box]));
    say("review-status", `keyframe ${state.frame}: ${out.retracked.length} segment(s) re-tracking`);
    await refreshReview(true);
  } catch (err) {
    say("review-status", err.message, true);
  }
}

// The tracker and parameters the form shows, sent when the video has no workflow yet or
// they differ from its own (they apply to the segments tracked from then on).
async function putWorkflow(videoId) {
  const tracker = $("wf-tracker").value;
  const params = parseParams($("wf-params").value);
  const size = $("wf-size").value;
  const wf = review.workflow;
  if (wf && wf.tracker === tracker && paramsText(wf.params) === paramsText(params)
      && wf.size === size) return;
  review.workflow = await api("PUT", `/api/videos/${videoId}/workflow`, { tracker, params, size });
}

// The box size applies to the merged track at once (no re-track): sent now when the video
// is in the workflow, else with its first keyframe.
async function changeSize() {
  if (!state.video || !review.workflow) return;
  try {
    const size = $("wf-size").value;
    review.workflow = await api("PUT", `/api/videos/${state.video.id}/workflow`, { size });
    say("review-status", `box sizes: ${size === "track" ? "tracked" : "the keyframes'"}`);
    await refreshReview(true);
  } catch (err) {
    say("review-status", err.message, true);
  }
}

// The form shows the workflow's settings (or the defaults, before the video has one): read
// only once the segments say there is one, so that a video not in the workflow asks nothing
// that answers 404.
async function loadWorkflow(videoId) {
  review.workflow = videoId ? await api("GET", `/api/videos/${videoId}/workflow`) : null;
  $("wf-tracker").value = review.workflow ? review.workflow.tracker : "timr-mt";
  $("wf-params").value = review.workflow ? paramsText(review.workflow.params) : "";
  $("wf-size").value = review.workflow ? review.workflow.size : "track";
}

async function deleteKeyframe() {
  if (!state.video) return;
  try {
    const out = await api("DELETE", `/api/videos/${state.video.id}/keyframes/${state.frame}`);
    state.keyframes = new Map(out.keyframes.map((k) => [k.frame, k.box]));
    say("review-status", `keyframe ${state.frame} deleted`);
    await refreshReview(true);
  } catch (err) {
    say("review-status", err.message, true);
  }
}

async function acceptFrame(frame) {
  try {
    const out = await api("POST", `/api/videos/${state.video.id}/review/${frame}/accept`);
    state.keyframes = new Map(out.keyframes.map((k) => [k.frame, k.box]));
    say("review-status", `frame ${frame} accepted as a keyframe`);
    await refreshReview(true);
  } catch (err) {
    say("review-status", err.message, true);
  }
}

async function setMethod(segment, method) {
  try {
    await api("PATCH", `/api/videos/${state.video.id}/segments/${segment.id}`, { method });
    await refreshReview(true);
  } catch (err) {
    say("review-status", err.message, true);
  }
}

function renderReview() {
  const body = $("segments").querySelector("tbody");
  body.replaceChildren();
  for (const s of review.segments) {
    const other = s.method === "track" ? "interpolate" : "track";
    const pct = s.state === "interpolated" ? "" : ` ${(100 * s.progress).toFixed(0)} %`;
    body.append(el("tr", {},
      el("td", {}, el("a", { href: "#", onclick: (e) => { e.preventDefault(); showFrame(Math.max(0, s.start_frame)); } },
        `${s.start_frame < 0 ? "start" : s.start_frame} – ${s.end_frame >= state.video.frames ? "end" : s.end_frame}`)),
      el("td", {}, s.method),
      el("td", {}, s.tracker),
      el("td", { class: `status-${s.state}` }, s.state + pct),
      el("td", {}, el("button", { type: "button", onclick: () => setMethod(s, other) }, other))));
  }
  const list = $("review-list");
  list.replaceChildren();
  for (const item of review.items) {
    list.append(el("li", { "data-frame": String(item.frame) },
      el("a", { href: "#", onclick: (e) => { e.preventDefault(); showFrame(item.frame); } },
        `frame ${item.frame}`),
      ` ${item.score.toFixed(2)} · ${item.reasons.join(", ")}`,
      item.first !== item.last ? ` (frames ${item.first}–${item.last})` : "",
      " ",
      el("button", { type: "button", onclick: () => acceptFrame(item.frame) }, "accept")));
  }
  if (!review.items.length) list.append(el("li", { class: "muted" }, review.busy ? "tracking…" : "nothing to check"));
}

async function refreshReview(force = false) {
  const section = reviewSection();
  const v = state.video;
  section.hidden = !v;
  if (!v) return;
  if (v.id !== review.videoId) {
    Object.assign(review, { videoId: v.id, revision: -1, segments: [], items: [], track: new Map() });
    force = true;
    await loadWorkflow(null);
  }
  const segs = await api("GET", `/api/videos/${v.id}/segments`);
  const inWorkflow = segs.workflow;
  if (inWorkflow && !review.workflow) await loadWorkflow(v.id); // new here, or by another client
  if (!force && !segs.busy && !review.busy && segs.revision === review.revision) return;
  review.segments = segs.segments;
  review.busy = segs.busy;
  review.revision = inWorkflow ? segs.revision : -1;
  review.items = inWorkflow ? (await api("GET", `/api/videos/${v.id}/review?limit=30`)).items : [];
  const track = await api("GET", `/api/videos/${v.id}/track?format=json`);
  review.track = new Map(track.track.map((e) => [e.frame, e.box]));
  renderReview();
  draw();
}

document.addEventListener("DOMContentLoaded", () => {
  const base = draw;
  // eslint-disable-next-line no-global-assign
  draw = function drawWithMergedTrack() {
    base();
    if (!state.video || state.video.id !== review.videoId || review.revision < 0) return;
    strokeBox($("frame-canvas").getContext("2d"), review.track.get(state.frame), "#ff00d4");
  };
  setInterval(() => { refreshReview().catch(() => {}); }, 1000);
});
