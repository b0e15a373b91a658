/*
 * aeromap serve's web app: new maps from a folder of photos, the task list, each task's map, and
 * change detection between two maps, all through this node's HTTP API (NodeODM's, plus
 * /task/{uuid}/stage and /aeromap/change). Plain JavaScript: no framework, no build, no CDN.
 *
 * - New map: the photos chosen (#files, #folder, or dropped on #drop) go up as
 *   /task/new/init → /task/new/upload/{uuid} (FILES_PER_REQUEST a request, PARALLEL_UPLOADS at
 *   once, retried unless the server says noRetry) → /task/new/commit/{uuid}.
 * - Tasks: every POLL_MS, /task/list, then each task's /info (with the console lines not shown
 *   yet) and, while it runs or when its state changed, its /stage. One
 *   <li class="task" data-uuid data-status data-kind> per task, newest first.
 * - Map: #map-frame shows the task's own viewer, /task/{uuid}/web/index.html; a task started
 *   from this page opens there when it completes.
 * - A reply {"error": ...} is shown in #error. With --token the page is opened as /?token=T and
 *   T goes on every call as a query parameter (the viewer's tiles use the cookie the server set).
 */
(function () {
  'use strict';

  const POLL_MS = 2000;
  const FILES_PER_REQUEST = 4;
  const BYTES_PER_REQUEST = 64 << 20;
  const PARALLEL_UPLOADS = 3;
  const ATTEMPTS = 3;
  const OUTPUT_LINES = 400;  // console lines kept per task
  const ACCEPTED = /\.(jpe?g|tiff?|png|dng|txt)$/i;  // photos, and gcp_list.txt / geo.txt beside them
  const STATUS = { 10: 'queued', 20: 'running', 30: 'failed', 40: 'completed', 50: 'canceled' };
  const MODES = { full: [], quick: [{ name: 'fast-orthophoto', value: true }], true: [{ name: 'true-ortho', value: true }] };
  const TOKEN = new URLSearchParams(location.search).get('token');

  const $ = (id) => document.getElementById(id);
  const tasks = {};            // uuid -> {uuid, row, info, stage, stageKey, lines, tail}
  const opening = new Set();   // tasks started here: their map opens when they complete
  let chosen = { files: [], folder: '' };
  let polling = false, pollAgain = false, errorSource = null, choicesKey = null;

  class ApiError extends Error {
    constructor(message, retry) { super(message); this.retry = retry; }
  }

  /** A URL of the API (relative to the page) with the token and `params` in its query. */
  function url(path, params) {
    const query = new URLSearchParams(params || {});
    if (TOKEN) query.set('token', TOKEN);
    return query.toString() ? path + '?' + query : path;
  }

  /** Calls the API: the JSON reply, or an ApiError with the message of {"error"}. */
  async function api(path, { params, form, method } = {}) {
    const body = form instanceof FormData || !form ? form : new URLSearchParams(form);
    let reply, data;
    try {
      reply = await fetch(url(path, params), { method: method || (body ? 'POST' : 'GET'), body: body });
    } catch (err) {
      throw new ApiError('the server cannot be reached (' + err.message + ')', true);
    }
    try {
      data = await reply.json();
    } catch (err) {
      throw new ApiError(path + ': HTTP ' + reply.status + ', not JSON', reply.status >= 500);
    }
    if (data && data.error) throw new ApiError(data.error, !data.noRetry);
    if (data && data.success === false) throw new ApiError(path + ' failed', false);
    return data;
  }

  function showError(message, source) {
    $('error-text').textContent = message;
    $('error').hidden = false;
    errorSource = source || 'action';
  }

  function clearError(source) {
    if (!source || errorSource === source) {
      $('error').hidden = true;
      errorSource = null;
    }
  }

  const count = (n, noun) => n + ' ' + noun + (n === 1 ? '' : 's');
  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

  function duration(seconds) {
    const s = Math.round(seconds), m = Math.floor(s / 60);
    if (s < 60) return s + ' s';
    return m < 60 ? m + ' min ' + (s % 60) + ' s' : Math.floor(m / 60) + ' h ' + (m % 60) + ' min';
  }

  // ---------------------------------------------------------------- new map

  /** Keeps the photos (and .txt files) of `files`; `folder` names the task by default. */
  function choose(files, folder) {
    files = Array.from(files);
    const kept = files.filter((f) => ACCEPTED.test(f.name));
    const photos = kept.filter((f) => !/\.txt$/i.test(f.name)).length;
    const relative = kept.length && kept[0].webkitRelativePath;
    chosen = { files: kept, folder: folder || (relative ? relative.split('/')[0] : '') };
    let text = photos ? count(photos, 'photo') + ' chosen' : 'No photos chosen';
    if (kept.length > photos) text += ' (and ' + count(kept.length - photos, 'text file') + ')';
    if (files.length > kept.length) text += '; ' + count(files.length - kept.length, 'other file') + ' left out';
    $('selection').textContent = text + '.';
    $('name').placeholder = chosen.folder || "the folder's name";
    $('start').disabled = photos === 0;
  }

  /** The files of dropped items, folders walked through; the first folder's name. */
  async function dropped(dataTransfer) {
    const entries = Array.from(dataTransfer.items || [])
      .map((item) => item.webkitGetAsEntry && item.webkitGetAsEntry()).filter(Boolean);
    if (!entries.length) return { files: Array.from(dataTransfer.files), folder: '' };
    const files = [];
    let folder = '';
    const walk = async (entry) => {
      if (entry.isFile) {
        files.push(await new Promise((resolve, reject) => entry.file(resolve, reject)));
      } else if (entry.isDirectory) {
        folder = folder || entry.name;
        const reader = entry.createReader();
        for (let batch; (batch = await new Promise((resolve, reject) => reader.readEntries(resolve, reject))).length;) {
          for (const child of batch) await walk(child);
        }
      }
    };
    for (const entry of entries) await walk(entry);
    return { files, folder };
  }

  /** `files` in groups of FILES_PER_REQUEST, at most BYTES_PER_REQUEST each (unless one file is larger). */
  function batches(files) {
    const out = [];
    let batch = [], bytes = 0;
    for (const file of files) {
      if (batch.length && (batch.length >= FILES_PER_REQUEST || bytes + file.size > BYTES_PER_REQUEST)) {
        out.push(batch);
        batch = [];
        bytes = 0;
      }
      batch.push(file);
      bytes += file.size;
    }
    if (batch.length) out.push(batch);
    return out;
  }

  async function uploadBatch(uuid, batch) {
    for (let attempt = 1; ; attempt++) {
      const form = new FormData();
      batch.forEach((file) => form.append('images', file, file.name));
      try {
        return await api('task/new/upload/' + uuid, { form });
      } catch (err) {
        if (!err.retry || attempt >= ATTEMPTS) throw err;
        await sleep(1000 * attempt);
      }
    }
  }

  async function start() {
    const files = chosen.files, total = files.length;
    const bar = $('upload-progress'), show = (text) => { $('upload-text').textContent = text; };
    let sent = 0, failed = false;
    $('start').disabled = true;
    $('upload').hidden = false;
    bar.max = total;
    bar.value = 0;
    show('0 / ' + total + ' files sent');
    try {
      const init = new FormData();
      init.append('name', $('name').value.trim() || chosen.folder);
      init.append('options', JSON.stringify(MODES[$('mode').value]));
      const { uuid } = await api('task/new/init', { form: init });
      const queue = batches(files);
      const worker = async () => {
        while (queue.length && !failed) {
          const batch = queue.shift();
          try {
            await uploadBatch(uuid, batch);
          } catch (err) {
            failed = true;
            throw err;
          }
          sent += batch.length;
          bar.value = sent;
          show(sent + ' / ' + total + ' files sent');
        }
      };
      await Promise.all(Array.from({ length: PARALLEL_UPLOADS }, worker));
      await api('task/new/commit/' + uuid, { method: 'POST' });
      show(total + ' / ' + total + ' files sent; the task is queued.');
      opening.add(uuid);
      $('files').value = $('folder').value = $('name').value = '';
      choose([], '');
      refresh();
    } catch (err) {
      showError('The new map could not be started: ' + err.message);
      show('stopped after ' + sent + ' / ' + total + ' files');
      $('start').disabled = false;
    }
  }

  // ---------------------------------------------------------------- tasks

  /** Fetches the task list and every task's state, then shows them. */
  async function refresh() {
    if (polling) {
      pollAgain = true;
      return;
    }
    polling = true;
    try {
      const uuids = (await api('task/list')).map((t) => t.uuid);
      Object.keys(tasks).filter((uuid) => !uuids.includes(uuid)).forEach(forget);
      await Promise.all(uuids.map((uuid) => refreshTask(uuid).catch((err) => {
        if (!/not found/.test(err.message)) throw err;  // removed meanwhile
      })));
      order();
      updateChoices();
      $('no-tasks').hidden = uuids.length > 0;
      $('tasks').dataset.refreshed = Number($('tasks').dataset.refreshed || 0) + 1;
      clearError('poll');
    } catch (err) {
      showError(err.message, 'poll');
    } finally {
      polling = false;
      if (pollAgain) {
        pollAgain = false;
        refresh();
      }
    }
  }

  async function refreshTask(uuid) {
    const task = tasks[uuid] || (tasks[uuid] = { uuid, row: newRow(uuid), lines: 0, tail: [] });
    let info = await api('task/' + uuid + '/info', { params: { with_output: task.lines } });
    if (task.info && info.dateCreated !== task.info.dateCreated) {  // restarted: a new console output
      task.lines = 0;
      task.tail = [];
      info = await api('task/' + uuid + '/info', { params: { with_output: 0 } });
    }
    const key = info.status.code + ':' + info.dateCreated;
    if (info.status.code <= 20 || key !== task.stageKey) {
      task.stage = await api('task/' + uuid + '/stage');
      task.stageKey = key;
    }
    task.info = info;
    render(task, info.output || []);
  }

  function newRow(uuid) {
    const row = $('task-template').content.firstElementChild.cloneNode(true);
    row.dataset.uuid = uuid;
    return row;
  }

  function forget(uuid) {
    tasks[uuid].row.remove();
    delete tasks[uuid];
    if ($('map-frame').dataset.uuid === uuid) showMap(null);
  }

  /** The task rows in the list, newest first. */
  function order() {
    const list = $('tasks');
    Object.values(tasks).filter((t) => t.info).sort((a, b) => b.info.dateCreated - a.info.dateCreated)
      .forEach((task, i) => {
        if (list.children[i] !== task.row) list.insertBefore(task.row, list.children[i] || null);
      });
  }

  /** What the stage line says: the stage and its counts while running, the results when done. */
  function stageText(info, stage) {
    const code = info.status.code;
    if (code === 10) return 'waiting in the queue';
    if (code === 20) {
      if (!stage.stage) return 'starting';
      const eta = stage.stage_eta_s > 0 ? ' · about ' + duration(stage.stage_eta_s) + ' left in this stage' : '';
      const total = stage.eta_s > 0 ? ', ' + duration(stage.eta_s) + ' in all' : '';
      return stage.stage + ' ' + stage.done + ' / ' + stage.total + eta + total;
    }
    const report = stage.report;
    if (code !== 40 || !report) return '';
    if (stage.kind === 'change') {
      return count(report.changes, 'changed area') + ', ' + Math.round(report.changed_area_m2) + ' m²';
    }
    return report.size_px[1] + ' × ' + report.size_px[0] + ' px at ' + (report.resolution_m * 100).toFixed(1) +
      ' cm, ' + report.photos_used + ' of ' + report.photos_total + ' photos, ' + report.mode + ' mode';
  }

  function render(task, output) {
    const { row, info, stage, uuid } = task;
    const code = info.status.code;
    const find = (selector) => row.querySelector(selector);
    row.dataset.status = code;
    row.dataset.kind = stage.kind;
    find('.name').textContent = info.name;
    find('.name').title = 'created ' + new Date(info.dateCreated).toLocaleString() + ', ' +
      (stage.kind === 'change' ? 'change detection' : info.imagesCount + ' photos');
    find('.status').textContent = STATUS[code] || String(code);
    find('.status').dataset.code = code;
    find('.time').textContent = info.processingTime >= 0 ? duration(info.processingTime / 1000) : '';
    const bar = find('progress');
    bar.value = info.progress;
    bar.title = Math.round(info.progress) + ' %';
    find('.stage').textContent = stageText(info, stage);
    find('.message').textContent = info.status.errorMessage || '';
    find('.open-map').hidden = !stage.has_map;
    find('.download').hidden = code !== 40;
    find('.download').href = url('task/' + uuid + '/download/all.zip');
    find('.cancel').hidden = code > 20;
    find('.restart').hidden = code <= 20;
    const pre = find('.output');
    if (output.length || !task.lines) {
      task.lines += output.length;
      task.tail = task.tail.concat(output).slice(-OUTPUT_LINES);
      const atEnd = pre.scrollTop + pre.clientHeight >= pre.scrollHeight - 4;
      pre.textContent = task.tail.join('\n');
      if (atEnd) pre.scrollTop = pre.scrollHeight;
    }
    if (code > 20 && opening.delete(uuid) && code === 40 && stage.has_map) showMap(uuid);
  }

  async function act(action, uuid) {
    if (action === 'remove' && !window.confirm('Remove this task and its results?')) return;
    try {
      await api('task/' + action, { form: { uuid } });
      refresh();
    } catch (err) {
      showError(action + ': ' + err.message);
    }
  }

  // ---------------------------------------------------------------- map and changes

  /** Shows the task's viewer in the map panel (none: empty). */
  function showMap(uuid) {
    const frame = $('map-frame');
    frame.src = uuid ? url('task/' + uuid + '/web/index.html') : 'about:blank';
    frame.dataset.uuid = uuid || '';
    $('map-title').textContent = uuid ? 'Map: ' + tasks[uuid].info.name : 'Map';
    Object.values(tasks).forEach((t) => t.row.classList.toggle('shown', t.uuid === uuid));
  }

  /** The completed map tasks as the choices of the change selects (oldest first), choices kept. */
  function updateChoices() {
    const maps = Object.values(tasks).filter((t) => t.info && t.stage.kind === 'map' && t.info.status.code === 40)
      .sort((a, b) => a.info.dateCreated - b.info.dateCreated);
    const key = maps.map((t) => t.uuid + ' ' + t.info.name).join('\n');
    if (key === choicesKey) return;
    choicesKey = key;
    const uuids = maps.map((t) => t.uuid);
    [['change-before', 2], ['change-after', 1]].forEach(([id, fromEnd]) => {
      const select = $(id), keep = select.value;
      select.replaceChildren(...maps.map((t) => new Option(t.info.name, t.uuid)));
      const fallback = uuids[Math.max(0, uuids.length - fromEnd)];
      select.value = uuids.includes(keep) ? keep : fallback || '';
    });
    updateChangeButton();
  }

  function updateChangeButton() {
    const before = $('change-before').value, after = $('change-after').value;
    $('change-run').disabled = !before || !after || before === after;
  }

  async function runChange() {
    $('change-run').disabled = true;
    try {
      const form = { before: $('change-before').value, after: $('change-after').value };
      const { uuid } = await api('aeromap/change', { form });
      opening.add(uuid);
      refresh();
    } catch (err) {
      showError('Change detection: ' + err.message);
    } finally {
      updateChangeButton();
    }
  }

  // ---------------------------------------------------------------- wiring

  function wire() {
    $('error-close').addEventListener('click', () => clearError());
    $('files').addEventListener('change', (e) => choose(e.target.files));
    $('folder').addEventListener('change', (e) => choose(e.target.files));
    $('start').addEventListener('click', start);
    const drop = $('drop');
    ['dragenter', 'dragover'].forEach((type) => drop.addEventListener(type, (e) => {
      e.preventDefault();
      drop.classList.add('over');
    }));
    drop.addEventListener('dragleave', () => drop.classList.remove('over'));
    drop.addEventListener('drop', (e) => {
      e.preventDefault();
      drop.classList.remove('over');
      dropped(e.dataTransfer).then(({ files, folder }) => choose(files, folder))
        .catch((err) => showError('The dropped files could not be read: ' + err.message));
    });
    $('tasks').addEventListener('click', (e) => {
      const button = e.target.closest('button');
      const row = e.target.closest('.task');
      if (!button || !row) return;
      const uuid = row.dataset.uuid;
      if (button.classList.contains('open-map')) showMap(uuid);
      else ['cancel', 'restart', 'remove'].filter((a) => button.classList.contains(a)).forEach((a) => act(a, uuid));
    });
    $('change-before').addEventListener('change', updateChangeButton);
    $('change-after').addEventListener('change', updateChangeButton);
    $('change-run').addEventListener('click', runChange);
  }

  async function poll() {
    await refresh();
    setTimeout(poll, POLL_MS);
  }

  wire();
  api('info').then((info) => {
    $('node-info').textContent = info.engine + ' ' + info.engineVersion + ' · ' + info.cpuCores + ' cores' +
      (info.maxImages ? ' · up to ' + info.maxImages + ' photos a task' : '');
  }).catch((err) => showError(err.message, 'poll'));
  poll();
}());
