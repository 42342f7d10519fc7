// oval audit report: in-page filters by status, task, object and free text. No external resources.
"use strict";

function applyFilters() {
  const want = {
    status: document.getElementById("f-status").value,
    task: document.getElementById("f-task").value,
    object: document.getElementById("f-object").value,
  };
  const text = document.getElementById("f-text").value.trim().toLowerCase();
  let shown = 0;
  for (const rec of document.querySelectorAll("article.rec")) {
    const match = Object.entries(want).every(([k, v]) => v === "" || rec.dataset[k] === v) &&
      (text === "" || rec.dataset.text.includes(text));
    rec.hidden = !match;
    if (match) shown += 1;
  }
  document.getElementById("shown").textContent = String(shown);
  document.getElementById("empty").style.display = shown === 0 ? "block" : "none";
}

function filterFromLink(event) {
  // Summary cells carry data-filter="status=no_part" etc.: clicking one filters the record list.
  const target = event.target.closest("[data-filter]");
  if (!target) return;
  event.preventDefault();
  const [key, value] = target.dataset.filter.split("=", 2);
  const select = document.getElementById("f-" + key);
  if (!select || ![...select.options].some((o) => o.value === value)) return;
  select.value = value;
  applyFilters();
  document.getElementById("records").scrollIntoView();
}

document.addEventListener("DOMContentLoaded", () => {
  for (const id of ["f-status", "f-task", "f-object"]) {
    document.getElementById(id).addEventListener("change", applyFilters);
  }
  document.getElementById("f-text").addEventListener("input", applyFilters);
  document.getElementById("f-reset").addEventListener("click", () => {
    for (const id of ["f-status", "f-task", "f-object", "f-text"]) document.getElementById(id).value = "";
    applyFilters();
  });
  document.body.addEventListener("click", filterFromLink);
  applyFilters();
});
