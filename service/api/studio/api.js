// The Studio's calls to the API: every one carries the tab's API key, when one was given, as
// `Authorization: Bearer`. The key lives in sessionStorage only (this tab, never a URL).
const KEY_STORE = 'semantic-bodies.api-key';

export class KeyError extends Error {}

export const apiKey = () => sessionStorage.getItem(KEY_STORE) ?? '';

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_STORE, key); else sessionStorage.removeItem(KEY_STORE);
}

export function api(url, options = {}) {
  const key = apiKey();
  if (!key) return fetch(url, options);
  return fetch(url, { ...options, headers: { ...options.headers, Authorization: `Bearer ${key}` } });
}

// the problem's detail as an Error; a 401 as a KeyError (the page points at the key field)
export async function problemError(response) {
  let detail = `${response.status} ${response.statusText}`;
  try { const p = await response.json(); detail = p.detail ?? p.title ?? detail; } catch { /* not JSON */ }
  if (response.status !== 401) return new Error(detail);
  return new KeyError(apiKey() ? 'API key refused (401): the server does not know this key; enter another above.'
    : 'This server needs an API key (401): enter it in the "API key" field above.');
}

export async function fetchOk(url, options) {
  const response = await api(url, options);
  if (!response.ok) throw await problemError(response);
  return response;
}

// a download link's file fetched with the key, then saved from a blob (a link cannot send a header)
export async function saveWithKey(link) {
  const url = URL.createObjectURL(await (await fetchOk(link.href)).blob());
  const save = Object.assign(document.createElement('a'), { href: url, download: link.download, hidden: true });
  document.body.append(save);
  save.click();
  save.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}
