// The service's public HTTP API (SPEC section 7), as any client sees it: the bearer token
// when the service has one, problem+json errors turned into ApiError.

const TOKEN_KEY = 'aobake-token';

export function token() {
  return sessionStorage.getItem(TOKEN_KEY) ?? '';
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** A 4xx or 5xx answer, with the problem's detail (RFC 9457) as its message. */
export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

async function problemOf(res) {
  let message = `${res.status} ${res.statusText}`;
  if ((res.headers.get('content-type') ?? '').includes('json')) {
    try {
      const problem = await res.json();
      message = `${res.status}: ${problem.detail ?? problem.title ?? res.statusText}`;
    } catch {
      // A body that is not JSON after all: the status line says enough.
    }
  }
  return new ApiError(res.status, message);
}

async function call(path, init = {}) {
  const headers = new Headers(init.headers ?? {});
  const bearer = token();
  if (bearer) headers.set('Authorization', `Bearer ${bearer}`);
  const res = await fetch(path, { ...init, headers });
  if (!res.ok) throw await problemOf(res);
  return res;
}

/** The OpenAPI document (an open route): the options form is built from it. */
export async function openapi() {
  const res = await fetch('/openapi.json');
  if (!res.ok) throw await problemOf(res);
  return res.json();
}

/**
 * Submits a model file as a job; `params` are the bake options (URLSearchParams). The
 * format comes from the file's extension when the service knows it, else from its bytes.
 */
export async function submit(file, params, formats) {
  const query = new URLSearchParams(params);
  const ext = file.name.includes('.') ? file.name.split('.').pop().toLowerCase() : '';
  if (formats.includes(ext)) query.set('format', ext);
  query.set('output', 'glb');
  const res = await call(`/v1/jobs?${query}`, {
    method: 'POST',
    headers: { 'Content-Type': 'application/octet-stream' },
    body: file,
  });
  return res.json();
}

export async function job(id) {
  return (await call(`/v1/jobs/${encodeURIComponent(id)}`)).json();
}

export async function result(id) {
  return (await call(`/v1/jobs/${encodeURIComponent(id)}/result`)).arrayBuffer();
}

export async function cancel(id) {
  await call(`/v1/jobs/${encodeURIComponent(id)}`, { method: 'DELETE' });
}
