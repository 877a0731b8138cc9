// Progressive enhancements for every page. Pages work without JavaScript.

// Ask before destructive form submissions (revoking tokens, disabling users).
document.addEventListener("submit", (event) => {
  const form = event.target;
  const question = form instanceof HTMLFormElement ? form.dataset.confirm : undefined;
  if (question && !window.confirm(question)) {
    event.preventDefault();
  }
});

// Copy buttons: <button data-copy="#selector">.
document.addEventListener("click", async (event) => {
  const button = event.target instanceof Element ? event.target.closest("[data-copy]") : null;
  if (!button) return;
  const source = document.querySelector(button.dataset.copy);
  if (!source) return;
  source.select();
  try {
    await navigator.clipboard.writeText(source.value);
    button.textContent = "Copied";
  } catch {
    // Clipboard access can be denied (e.g. insecure origin); the text stays selected for Ctrl+C.
    button.textContent = "Press Ctrl+C";
  }
});

/** The CSRF token of this page, for scripts that send state-changing requests. */
export function csrfToken() {
  return document.querySelector('meta[name="csrf-token"]')?.content ?? "";
}
