// A click on a BEV picture opens its full-size PNG in a new tab. The link is a data: URI (the page is one
// offline file), and browsers refuse to open data: URIs as pages, so it is handed over as a Blob URL.
(function () {
  document.querySelectorAll('a.bev-full').forEach(function (a) {
    a.addEventListener('click', function (event) {
      var href = a.getAttribute('href') || '', comma = href.indexOf(',');
      if (href.lastIndexOf('data:', 0) !== 0 || comma < 0) return;
      var bytes = atob(href.slice(comma + 1)), buf = new Uint8Array(bytes.length);
      for (var i = 0; i < bytes.length; i++) buf[i] = bytes.charCodeAt(i);
      var url = URL.createObjectURL(new Blob([buf], {type: href.slice(5, href.indexOf(';'))}));
      event.preventDefault();
      // A pop-up blocker makes window.open return null: then the picture opens in this tab.
      if (!window.open(url, '_blank')) window.location.href = url;
    });
  });
})();
