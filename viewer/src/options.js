// The bake options form, built from the service's OpenAPI document: the query parameters
// of POST /v1/jobs, so the page offers exactly what this service accepts, with its
// descriptions, defaults and limits.

// Output choices the viewer makes itself (it shows a GLB), and the test hook.
const NOT_OFFERED = new Set(['output', 'format', 'color-depth', 'rgb-shade', 'test-hook']);

function resolve(doc, schema) {
  if (!schema) return {};
  if (schema.$ref) return resolve(doc, doc.components.schemas[schema.$ref.split('/').pop()]);
  if (schema.items) return { ...schema, items: resolve(doc, schema.items) };
  return schema;
}

/** The options a bake takes: `{name, description, schema}` with references resolved. */
export function bakeOptions(doc) {
  const op = doc.paths?.['/v1/jobs']?.post;
  return (op?.parameters ?? [])
    .filter((p) => p.in === 'query' && !NOT_OFFERED.has(p.name))
    .map((p) => ({ name: p.name, description: p.description ?? '', schema: resolve(doc, p.schema) }));
}

/** The input formats the service names in its `format` parameter. */
export function inputFormats(doc) {
  const param = doc.paths?.['/v1/jobs']?.post?.parameters?.find((p) => p.name === 'format');
  return resolve(doc, param?.schema).enum ?? [];
}

function control(option) {
  const { name, schema } = option;
  if (schema.type === 'array' && schema.items?.enum) {
    const box = document.createElement('span');
    box.className = 'choices';
    for (const value of schema.items.enum) {
      const label = document.createElement('label');
      const check = document.createElement('input');
      check.type = 'checkbox';
      check.value = value;
      check.dataset.option = name;
      label.append(check, ` ${value}`);
      box.append(label);
    }
    return box;
  }
  if (schema.enum || schema.type === 'boolean') {
    const select = document.createElement('select');
    select.dataset.option = name;
    const values = schema.enum ?? ['true', 'false'];
    select.append(new Option('default', ''));
    for (const value of values) select.append(new Option(String(value), String(value)));
    return select;
  }
  const input = document.createElement('input');
  input.dataset.option = name;
  if (schema.type === 'integer' || schema.type === 'number') {
    input.type = 'number';
    input.step = schema.type === 'integer' ? '1' : 'any';
    if (schema.minimum !== undefined) input.min = schema.minimum;
    if (schema.maximum !== undefined) input.max = schema.maximum;
  } else {
    input.type = 'text';
  }
  input.placeholder = schema.default !== undefined ? String(schema.default) : (option.example ?? 'default');
  return input;
}

/** Fills `form` with one row per option; returns a function that reads the chosen values. */
export function buildForm(form, options) {
  form.replaceChildren();
  for (const option of options) {
    const row = document.createElement('label');
    row.className = 'option';
    row.title = option.description;
    const name = document.createElement('span');
    name.textContent = option.name;
    row.append(name, control(option));
    form.append(row);
  }
  return () => chosen(form);
}

/** Only the options the user set: the service's defaults stay the defaults. */
function chosen(form) {
  const params = new URLSearchParams();
  const lists = new Map();
  for (const el of form.querySelectorAll('[data-option]')) {
    const name = el.dataset.option;
    if (el.type === 'checkbox') {
      if (el.checked) lists.set(name, [...(lists.get(name) ?? []), el.value]);
    } else if (el.value !== '') {
      params.set(name, el.value);
    }
  }
  for (const [name, values] of lists) params.set(name, values.join(','));
  return params;
}
