// The submission form: uploads with a progress bar (XMLHttpRequest reports upload progress;
// fetch does not), then opens the new submission's page.
import { csrfToken } from "/static/js/portal.js";

const form = document.getElementById("submit-form");
const progress = document.getElementById("upload-progress");
const message = document.getElementById("upload-message");
const button = document.getElementById("submit-button");

form?.addEventListener("submit", (event) => {
  event.preventDefault();
  const data = new FormData(form);
  const xhr = new XMLHttpRequest();
  xhr.open("POST", form.action);
  xhr.setRequestHeader("X-CSRF-Token", csrfToken());
  xhr.setRequestHeader("Accept", "application/json");
  progress.hidden = false;
  progress.value = 0;
  button.disabled = true;
  message.textContent = "Uploading…";
  xhr.upload.addEventListener("progress", (e) => {
    if (e.lengthComputable) progress.value = Math.round((e.loaded / e.total) * 100);
  });
  xhr.upload.addEventListener("load", () => {
    progress.value = 100;
    message.textContent = "Uploaded; checking the package…";
  });
  xhr.addEventListener("load", () => {
    let body = {};
    try {
      body = JSON.parse(xhr.responseText);
    } catch {
      body = { error: `the server answered ${xhr.status}` };
    }
    if (xhr.status === 201) {
      progress.value = 100;
      message.textContent = `Accepted: submission #${body.id} is ${body.state}. Opening it…`;
      setTimeout(() => { window.location.assign(body.url); }, 1200);
    } else if (body.code === "duplicate_package" && xhr.getResponseHeader("Location")) {
      // The same package again: link the first entry and offer to enter it anyway.
      button.disabled = false;
      const first = document.createElement("a");
      first.href = xhr.getResponseHeader("Location");
      first.textContent = `your earlier entry of it (${first.getAttribute("href")})`;
      message.replaceChildren("Not accepted: you entered this package on this board already; see ", first,
        ". To make a new entry of it anyway, tick the box below and upload again.");
      message.className = "field-error";
      document.getElementById("duplicate-choice").hidden = false;
    } else {
      button.disabled = false;
      message.textContent = `Not accepted: ${body.error ?? xhr.statusText}`;
      message.className = "field-error";
    }
  });
  xhr.addEventListener("error", () => {
    button.disabled = false;
    message.textContent = "The upload failed (network error); try again.";
    message.className = "field-error";
  });
  xhr.send(data);
});
