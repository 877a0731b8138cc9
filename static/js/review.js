// Keyboard review: A accept, R reject, N needs review, J/K next/previous, Space play or
// pause the video, / to the reason. Keys typed into a field stay the field's.
const form = document.getElementById("review-form");
const video = document.getElementById("review-video");

function typing(target) {
  return target instanceof HTMLInputElement || target instanceof HTMLTextAreaElement || target instanceof HTMLSelectElement || target?.isContentEditable;
}

document.addEventListener("keydown", (e) => {
  if (e.ctrlKey || e.metaKey || e.altKey || typing(e.target)) return;
  const decide = { a: "review-accept", r: "review-reject", n: "review-hold" }[e.key.toLowerCase()];
  const go = { j: "review-next", k: "review-prev" }[e.key.toLowerCase()];
  if (decide && form) {
    e.preventDefault();
    form.requestSubmit(document.getElementById(decide));
  } else if (go) {
    const link = document.getElementById(go);
    if (link) {
      e.preventDefault();
      window.location.assign(link.href);
    }
  } else if (e.key === " " && video && !(e.target instanceof HTMLButtonElement)) {
    e.preventDefault();
    if (video.paused) video.play(); else video.pause();
  } else if (e.key === "/" && form) {
    e.preventDefault();
    document.getElementById("review-note").focus();
  }
});
