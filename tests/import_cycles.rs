//! Zero import cycles between source files, held by a test.
//!
//! The test reads every `.rs` file under `src/`, `protocols/src/` and `sim/`, finds each crate's
//! module tree from its root (`src/lib.rs`, `src/main.rs`, `sim/main.rs`, `protocols/src/lib.rs`)
//! through the `mod x;` declarations, and maps every path that names an item of the same crate
//! (`crate::a::b::C`, `super::C`, `self::a::C`, a child module `a::C`, a name brought in by `use`,
//! and every leaf of a `use` group) to the file module that defines it: the longest prefix of the
//! path that is a file, followed through that file's `use` bindings when the rest names a
//! re-export. That gives one edge per (file, file) pair; a `mod x;` declaration is not an edge, a
//! `pub use x::Y` is, so a child importing from its parent whose file imports from the child is a
//! cycle. Comments (and so intra-doc links), string literals and `#[cfg(test)]` items (unit tests
//! may import across the layers they test) are not read. The test fails naming every cycle, one
//! per strongly connected component, with all the files of each.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A lexical token: an identifier (`$crate` included) or one punctuation character (`::` is one
/// token).
#[derive(Debug, Clone, PartialEq, Eq)]
enum Tok {
    Ident(String),
    Punct(&'static str),
    Other(char),
}

/// Tokens of Rust source with comments, string, byte-string, raw-string and char literals removed
/// (a literal becomes `Other('"')`, so two paths either side of it never join).
fn tokenize(src: &str) -> Vec<Tok> {
    let c: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    let n = c.len();
    while i < n {
        let ch = c[i];
        if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && i + 1 < n && c[i + 1] == '/' {
            while i < n && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && i + 1 < n && c[i + 1] == '*' {
            let mut depth = 0;
            while i < n {
                if c[i] == '/' && i + 1 < n && c[i + 1] == '*' {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && i + 1 < n && c[i + 1] == '/' {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if let Some((hashes, body)) = raw_string_start(&c, i) {
            i = body;
            'raw: while i < n {
                if c[i] == '"' {
                    let mut k = 0;
                    while k < hashes && i + 1 + k < n && c[i + 1 + k] == '#' {
                        k += 1;
                    }
                    if k == hashes {
                        i += 1 + hashes;
                        break 'raw;
                    }
                }
                i += 1;
            }
            out.push(Tok::Other('"'));
        } else if ch == '"' || (ch == 'b' && i + 1 < n && c[i + 1] == '"') {
            i += if ch == 'b' { 2 } else { 1 };
            while i < n && c[i] != '"' {
                if c[i] == '\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
            out.push(Tok::Other('"'));
        } else if ch == '\'' || (ch == 'b' && i + 1 < n && c[i + 1] == '\'') {
            let start = if ch == 'b' { i + 1 } else { i };
            // A char literal ('a', '\n', '\u{1F600}') or a lifetime ('a).
            if start + 2 < n && c[start + 1] == '\\' {
                let mut j = start + 2;
                while j < n && c[j] != '\'' {
                    j += 1;
                }
                i = j + 1;
                out.push(Tok::Other('\''));
            } else if start + 2 < n && c[start + 2] == '\'' {
                i = start + 3;
                out.push(Tok::Other('\''));
            } else {
                // A lifetime: skip the quote, the identifier follows as a token of its own.
                i = start + 1;
                out.push(Tok::Other('\''));
            }
        } else if ch.is_alphabetic() || ch == '_' || ch == '$' {
            let start = i;
            i += 1;
            while i < n && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            let word: String = c[start..i].iter().collect();
            let word = word.strip_prefix("r#").map(str::to_string).unwrap_or(word);
            out.push(Tok::Ident(word));
        } else if ch == ':' && i + 1 < n && c[i + 1] == ':' {
            out.push(Tok::Punct("::"));
            i += 2;
        } else {
            out.push(match ch {
                '{' => Tok::Punct("{"),
                '}' => Tok::Punct("}"),
                ',' => Tok::Punct(","),
                ';' => Tok::Punct(";"),
                '*' => Tok::Punct("*"),
                '#' => Tok::Punct("#"),
                other => Tok::Other(other),
            });
            i += 1;
        }
    }
    out
}

/// `Some((hashes, index of the first body char))` when a raw (byte) string starts at `i`.
fn raw_string_start(c: &[char], i: usize) -> Option<(usize, usize)> {
    let mut j = i;
    if c.get(j) == Some(&'b') {
        j += 1;
    }
    if c.get(j) != Some(&'r') {
        return None;
    }
    if i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_') {
        return None;
    }
    j += 1;
    let mut hashes = 0;
    while c.get(j) == Some(&'#') {
        hashes += 1;
        j += 1;
    }
    (c.get(j) == Some(&'"')).then_some((hashes, j + 1))
}

fn ident(t: Option<&Tok>) -> Option<&str> {
    match t {
        Some(Tok::Ident(s)) => Some(s),
        _ => None,
    }
}

/// One `use` leaf: the path as written and the name it binds (`None` for a glob).
#[derive(Debug, Clone)]
struct UseLeaf {
    path: Vec<String>,
    binds: Option<String>,
}

/// Expands a use tree starting at `toks[*i]` under `prefix`, advancing `*i` past it.
fn use_tree(toks: &[Tok], i: &mut usize, prefix: Vec<String>, out: &mut Vec<UseLeaf>) {
    let mut path = prefix;
    loop {
        match toks.get(*i) {
            Some(Tok::Punct("::")) => *i += 1,
            Some(Tok::Punct("{")) => {
                *i += 1;
                loop {
                    match toks.get(*i) {
                        Some(Tok::Punct("}")) => {
                            *i += 1;
                            return;
                        }
                        Some(Tok::Punct(",")) => *i += 1,
                        None => return,
                        _ => use_tree(toks, i, path.clone(), out),
                    }
                }
            }
            Some(Tok::Punct("*")) => {
                *i += 1;
                out.push(UseLeaf { path, binds: None });
                return;
            }
            Some(Tok::Ident(s)) if s == "as" => {
                *i += 1;
                let name = ident(toks.get(*i)).unwrap_or("_").to_string();
                *i += 1;
                out.push(UseLeaf {
                    path,
                    binds: (name != "_").then_some(name),
                });
                return;
            }
            Some(Tok::Ident(s)) => {
                if s == "self" && !path.is_empty() {
                    // `a::{self, ..}` binds `a` itself.
                } else {
                    path.push(s.clone());
                }
                *i += 1;
            }
            _ => {
                let binds = path.last().cloned();
                out.push(UseLeaf { path, binds });
                return;
            }
        }
    }
}

/// What one file says: its `mod x;` children, its `use` leaves (with the inline module they sit
/// in) and every other multi-segment path (with its inline module).
#[derive(Debug, Default)]
struct FileSyntax {
    /// `mod x;` declarations at the file's top level.
    children: Vec<String>,
    /// (inline module stack, leaf).
    uses: Vec<(Vec<String>, UseLeaf)>,
    /// (inline module stack, path segments).
    paths: Vec<(Vec<String>, Vec<String>)>,
}

fn parse_file(src: &str) -> FileSyntax {
    let toks = tokenize(src);
    let mut syn = FileSyntax::default();
    // Inline modules: (name, brace depth at which its body opened).
    let mut inline: Vec<(String, usize)> = Vec::new();
    let mut depth = 0usize;
    let mut i = 0;
    while i < toks.len() {
        match &toks[i] {
            Tok::Punct("#") if is_cfg_test(&toks, i) => {
                let (end, test_child) = skip_test_item(&toks, i);
                syn.children.extend(test_child);
                i = end;
            }
            Tok::Punct("{") => {
                depth += 1;
                i += 1;
            }
            Tok::Punct("}") => {
                if inline.last().is_some_and(|(_, d)| *d == depth) {
                    inline.pop();
                }
                depth = depth.saturating_sub(1);
                i += 1;
            }
            Tok::Ident(kw) if kw == "mod" => {
                let name = ident(toks.get(i + 1)).map(str::to_string);
                match (name, toks.get(i + 2)) {
                    (Some(name), Some(Tok::Punct(";"))) => {
                        if inline.is_empty() {
                            syn.children.push(name);
                        }
                        i += 3;
                    }
                    (Some(name), Some(Tok::Punct("{"))) => {
                        depth += 1;
                        inline.push((name, depth));
                        i += 3;
                    }
                    _ => i += 1,
                }
            }
            Tok::Ident(kw) if kw == "use" => {
                i += 1;
                let mut leaves = Vec::new();
                use_tree(&toks, &mut i, Vec::new(), &mut leaves);
                let stack: Vec<String> = inline.iter().map(|(n, _)| n.clone()).collect();
                for leaf in leaves {
                    syn.uses.push((stack.clone(), leaf));
                }
            }
            Tok::Ident(first) => {
                let preceded_by_path = i > 0 && toks[i - 1] == Tok::Punct("::");
                if !preceded_by_path && toks.get(i + 1) == Some(&Tok::Punct("::")) {
                    let mut segs = vec![first.clone()];
                    let mut j = i + 1;
                    while toks.get(j) == Some(&Tok::Punct("::")) {
                        match ident(toks.get(j + 1)) {
                            Some(s) => {
                                segs.push(s.to_string());
                                j += 2;
                            }
                            None => break,
                        }
                    }
                    let stack: Vec<String> = inline.iter().map(|(n, _)| n.clone()).collect();
                    syn.paths.push((stack, segs));
                    i = j;
                } else {
                    i += 1;
                }
            }
            _ => i += 1,
        }
    }
    syn
}

/// Whether `toks[i..]` starts with `#[cfg(test)]`.
fn is_cfg_test(toks: &[Tok], i: usize) -> bool {
    let want = [
        Tok::Punct("#"),
        Tok::Other('['),
        Tok::Ident("cfg".into()),
        Tok::Other('('),
        Tok::Ident("test".into()),
        Tok::Other(')'),
        Tok::Other(']'),
    ];
    toks.get(i..i + want.len()) == Some(&want[..])
}

/// Skips a `#[cfg(test)]` item (test code is not part of the library's import graph): its
/// attributes, then the item up to its `;` or the end of its first `{ .. }` block. Returns the
/// index after it and, for a `mod x;`, the child's name (its file is test code too).
fn skip_test_item(toks: &[Tok], mut i: usize) -> (usize, Option<String>) {
    while toks.get(i) == Some(&Tok::Punct("#")) {
        // `#[ .. ]` with nested brackets.
        let mut level = 0;
        i += 1;
        while let Some(t) = toks.get(i) {
            i += 1;
            match t {
                Tok::Other('[') => level += 1,
                Tok::Other(']') => {
                    level -= 1;
                    if level == 0 {
                        break;
                    }
                }
                _ => {}
            }
        }
    }
    let mut child = None;
    let mut level = 0;
    let start = i;
    while let Some(t) = toks.get(i) {
        i += 1;
        match t {
            Tok::Punct("{") => level += 1,
            Tok::Punct("}") => {
                level -= 1;
                if level == 0 {
                    break;
                }
            }
            Tok::Punct(";") if level == 0 => {
                if let (Some(Tok::Ident(kw)), Some(name)) =
                    (toks.get(i - 3), ident(toks.get(i - 2)))
                {
                    if kw == "mod" && i - 3 >= start {
                        child = Some(format!("#test:{name}"));
                    }
                }
                break;
            }
            _ => {}
        }
    }
    (i, child)
}

/// One crate's files: module path -> file, and each file's syntax.
struct Crate {
    files: BTreeMap<Vec<String>, PathBuf>,
    syntax: BTreeMap<Vec<String>, FileSyntax>,
}

/// Walks a crate's module tree from `root` through its `mod x;` declarations.
fn load_crate(root: &Path) -> Crate {
    let mut krate = Crate {
        files: BTreeMap::new(),
        syntax: BTreeMap::new(),
    };
    let mut todo = vec![(Vec::<String>::new(), root.to_path_buf(), false)];
    while let Some((module, file, in_test)) = todo.pop() {
        let src =
            std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        let syn = parse_file(&src);
        let dir = match file.file_name().and_then(|f| f.to_str()) {
            Some("lib.rs" | "main.rs" | "mod.rs") => file.parent().unwrap().to_path_buf(),
            _ => file.with_extension(""),
        };
        for child in &syn.children {
            let (child, test_only) = match child.strip_prefix("#test:") {
                Some(name) => (name, true),
                None => (child.as_str(), false),
            };
            let flat = dir.join(format!("{child}.rs"));
            let nested = dir.join(child).join("mod.rs");
            let path = if flat.exists() { flat } else { nested };
            assert!(
                path.exists(),
                "{}: mod {child}; has no file",
                file.display()
            );
            let mut m = module.clone();
            m.push(child.to_string());
            todo.push((m, path, test_only || in_test));
        }
        let syn = if in_test { FileSyntax::default() } else { syn };
        krate.files.insert(module.clone(), file);
        krate.syntax.insert(module, syn);
    }
    krate
}

/// The absolute path (from the crate root) that `segs`, written in file module `file` inside
/// inline modules `inline`, names; `None` for other crates, std and local names.
fn absolute(
    krate: &Crate,
    file: &[String],
    inline: &[String],
    segs: &[String],
    follow_bindings: bool,
) -> Option<Vec<String>> {
    let mut here: Vec<String> = file.iter().chain(inline).cloned().collect();
    let first = segs.first()?;
    match first.as_str() {
        "crate" | "$crate" => return Some(segs[1..].to_vec()),
        "self" => {
            here.extend(segs[1..].iter().cloned());
            return Some(here);
        }
        "super" => {
            let mut k = 0;
            while segs.get(k).map(String::as_str) == Some("super") {
                here.pop()?;
                k += 1;
            }
            here.extend(segs[k..].iter().cloned());
            return Some(here);
        }
        _ => {}
    }
    // A child module of the current module.
    let mut child = here.clone();
    child.push(first.clone());
    if krate.files.contains_key(&child) && inline.is_empty() {
        here.extend(segs.iter().cloned());
        return Some(here);
    }
    // A name this file's `use` brought in at the same inline level.
    if follow_bindings {
        let syn = &krate.syntax[file];
        for (stack, leaf) in &syn.uses {
            if stack == inline && leaf.binds.as_deref() == Some(first.as_str()) {
                let base = absolute(krate, file, stack, &leaf.path, false)?;
                let mut full = base;
                full.extend(segs[1..].iter().cloned());
                return Some(full);
            }
        }
    }
    None
}

/// The file that defines what the absolute path `abs` names: the longest prefix that is a file,
/// followed through that file's top-level `use` bindings (re-exports) when the path goes on.
/// `None` when the path names a module itself (using nothing from it).
fn defining_file(krate: &Crate, abs: &[String], hops: usize) -> Option<Vec<String>> {
    let mut k = abs.len();
    while k > 0 && !krate.files.contains_key(&abs[..k]) {
        k -= 1;
    }
    let file = abs[..k].to_vec();
    let rest = &abs[k..];
    let name = rest.first()?;
    if hops < 16 {
        for (stack, leaf) in &krate.syntax[&file].uses {
            if stack.is_empty() && leaf.binds.as_deref() == Some(name.as_str()) {
                if let Some(mut target) = absolute(krate, &file, &[], &leaf.path, false) {
                    target.extend(rest[1..].iter().cloned());
                    if target != abs {
                        return defining_file(krate, &target, hops + 1).or(Some(file));
                    }
                }
            }
        }
    }
    Some(file)
}

/// File -> files it imports from, within each crate (file paths relative to `root`).
fn file_graph(root: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut graph = BTreeMap::new();
    for crate_root in [
        "src/lib.rs",
        "src/main.rs",
        "sim/main.rs",
        "protocols/src/lib.rs",
    ] {
        let krate = load_crate(&root.join(crate_root));
        let name = |m: &Vec<String>| {
            krate.files[m]
                .strip_prefix(root)
                .unwrap()
                .display()
                .to_string()
        };
        for (module, syn) in &krate.syntax {
            let from = name(module);
            let mut targets = BTreeSet::new();
            let refs = syn
                .uses
                .iter()
                .map(|(stack, leaf)| (stack, &leaf.path, false))
                .chain(syn.paths.iter().map(|(stack, p)| (stack, p, true)));
            for (stack, segs, follow) in refs {
                let Some(abs) = absolute(&krate, module, stack, segs, follow) else {
                    continue;
                };
                if let Some(target) = defining_file(&krate, &abs, 0) {
                    if &target != module {
                        targets.insert(name(&target));
                    }
                }
            }
            graph
                .entry(from)
                .or_insert_with(BTreeSet::new)
                .extend(targets);
        }
    }
    graph
}

/// Every strongly connected component of more than one node, each as one concrete cycle
/// (`a -> b -> a`), in a stable order.
fn cycles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    components(graph)
        .into_iter()
        .map(|(cycle, _)| cycle)
        .collect()
}

/// Every strongly connected component of more than one node: one concrete cycle through it and
/// all its members.
fn components(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<(Vec<String>, Vec<String>)> {
    // Tarjan's algorithm, iterative enough for a few hundred files (recursion depth = path length).
    struct State<'g> {
        graph: &'g BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'g str, usize>,
        low: BTreeMap<&'g str, usize>,
        stack: Vec<&'g str>,
        on_stack: BTreeSet<&'g str>,
        next: usize,
        sccs: Vec<Vec<&'g str>>,
    }
    fn visit<'g>(s: &mut State<'g>, v: &'g str) {
        s.index.insert(v, s.next);
        s.low.insert(v, s.next);
        s.next += 1;
        s.stack.push(v);
        s.on_stack.insert(v);
        let graph = s.graph;
        for w in graph.get(v).into_iter().flatten() {
            let w = w.as_str();
            if !s.index.contains_key(w) {
                visit(s, w);
                let lw = s.low[w];
                let lv = s.low[v];
                s.low.insert(v, lv.min(lw));
            } else if s.on_stack.contains(w) {
                let iw = s.index[w];
                let lv = s.low[v];
                s.low.insert(v, lv.min(iw));
            }
        }
        if s.low[v] == s.index[v] {
            let mut scc = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on_stack.remove(w);
                scc.push(w);
                if w == v {
                    break;
                }
            }
            s.sccs.push(scc);
        }
    }
    let mut s = State {
        graph,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        next: 0,
        sccs: Vec::new(),
    };
    for v in graph.keys() {
        if !s.index.contains_key(v.as_str()) {
            visit(&mut s, v);
        }
    }
    let mut out = Vec::new();
    for scc in s.sccs.into_iter().filter(|c| c.len() > 1) {
        let members: BTreeSet<&str> = scc.iter().copied().collect();
        let start = *members.iter().next().unwrap();
        // Shortest way back to `start` inside the component (breadth first).
        let mut prev: BTreeMap<&str, &str> = BTreeMap::new();
        let mut queue = std::collections::VecDeque::from([start]);
        let mut last = None;
        'bfs: while let Some(v) = queue.pop_front() {
            for w in &graph[v] {
                let w = w.as_str();
                if w == start {
                    last = Some(v);
                    break 'bfs;
                }
                if members.contains(w) && !prev.contains_key(w) {
                    prev.insert(w, v);
                    queue.push_back(w);
                }
            }
        }
        let mut cycle = vec![start.to_string()];
        let mut v = last.unwrap();
        let mut back = Vec::new();
        while v != start {
            back.push(v.to_string());
            v = prev[v];
        }
        back.reverse();
        cycle.extend(back);
        cycle.push(start.to_string());
        out.push((cycle, members.iter().map(|m| m.to_string()).collect()));
    }
    out.sort();
    out
}

fn every_rs_file(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            every_rs_file(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn no_import_cycles_between_files() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let graph = file_graph(root);
    // Every file under src/, protocols/src/ and sim/ is in a crate's module tree (none skipped).
    let mut files = Vec::new();
    every_rs_file(&root.join("src"), &mut files);
    every_rs_file(&root.join("protocols/src"), &mut files);
    every_rs_file(&root.join("sim"), &mut files);
    for file in files {
        let rel = file.strip_prefix(root).unwrap().display().to_string();
        assert!(
            graph.contains_key(&rel),
            "{rel} is in no crate's module tree"
        );
    }
    let found = components(&graph);
    let text: Vec<String> = found
        .iter()
        .map(|(cycle, members)| {
            format!(
                "{}\n    (all files of this cycle: {})",
                cycle.join(" -> "),
                members.join(", ")
            )
        })
        .collect();
    assert!(
        found.is_empty(),
        "{} import cycle(s) between files:\n{}",
        found.len(),
        text.join("\n")
    );
}

fn graph_of(edges: &[(&str, &str)]) -> BTreeMap<String, BTreeSet<String>> {
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (a, b) in edges {
        g.entry(a.to_string()).or_default().insert(b.to_string());
        g.entry(b.to_string()).or_default();
    }
    g
}

#[test]
fn cycle_finder_names_a_made_up_cycle() {
    let g = graph_of(&[("a", "b"), ("b", "c"), ("c", "a"), ("c", "d"), ("d", "e")]);
    assert_eq!(cycles(&g), vec![vec!["a", "b", "c", "a"]]);
    let acyclic = graph_of(&[("a", "b"), ("b", "c"), ("a", "c")]);
    assert!(cycles(&acyclic).is_empty());
    let two = graph_of(&[("a", "b"), ("b", "a"), ("x", "y"), ("y", "x")]);
    assert_eq!(cycles(&two).len(), 2);
}

/// A made-up crate on disk, with the edge kinds the real one uses: a `use` group, `super::`,
/// a re-export in a parent, a child module path and a comment and string that must not count.
#[test]
fn file_graph_maps_references_to_defining_files() {
    let dir = std::env::temp_dir().join(format!("import-cycles-{}", std::process::id()));
    let write = |rel: &str, text: &str| {
        let path = dir.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    };
    write("src/lib.rs", "pub mod a;\npub mod b;\n");
    write(
        "src/a/mod.rs",
        "pub mod inner;\npub use inner::Thing;\npub struct Shared;\n",
    );
    write(
        "src/a/inner.rs",
        "use super::Shared;\n/// [`crate::b::B`]\npub struct Thing(Shared);\nconst S: &str = \"crate::b::B\";\n",
    );
    write(
        "src/b.rs",
        "use crate::a::{self, Thing};\npub struct B(Thing);\nfn f() { let _ = a::Shared; }\n\
         #[cfg(test)]\nmod tests { use crate::c::C; }\n#[cfg(test)]\nmod c;\n",
    );
    write("src/b/c.rs", "pub struct C(crate::b::B);\n");
    write("src/main.rs", "fn main() {}\n");
    write("sim/main.rs", "fn main() {}\n");
    write("protocols/src/lib.rs", "pub mod x;\npub mod y;\n");
    write("protocols/src/x.rs", "pub struct X(crate::y::Y);\n");
    write(
        "protocols/src/y.rs",
        "pub struct Y;\nfn g(_: &crate::x::X) {}\n",
    );
    let g = file_graph(&dir);
    let edges = |f: &str| g[f].iter().cloned().collect::<Vec<_>>();
    assert_eq!(edges("src/b.rs"), ["src/a/inner.rs", "src/a/mod.rs"]);
    assert_eq!(edges("src/a/mod.rs"), ["src/a/inner.rs"]);
    assert_eq!(edges("src/a/inner.rs"), ["src/a/mod.rs"]);
    assert!(
        edges("src/b/c.rs").is_empty(),
        "a test-only file has no edges"
    );
    assert_eq!(
        cycles(&g),
        vec![
            vec![
                "protocols/src/x.rs",
                "protocols/src/y.rs",
                "protocols/src/x.rs"
            ],
            vec!["src/a/inner.rs", "src/a/mod.rs", "src/a/inner.rs"],
        ]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Prints the file graph, one file and its imports a line, for a look at the layering:
/// `cargo test --test import_cycles -- --ignored --nocapture print_graph`.
#[test]
#[ignore = "a tool: prints the graph"]
fn print_graph() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for (f, ts) in file_graph(root) {
        println!("{f}: {}", ts.into_iter().collect::<Vec<_>>().join(" "));
    }
}
